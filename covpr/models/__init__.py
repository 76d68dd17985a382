"""Backbone (ResNet18), NetVLAD or GeM pooling, descriptor fusion and their composition :class:`PlaceNet`."""
