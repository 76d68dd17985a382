"""Triplet training with hard-negative mining from a descriptor cache."""
