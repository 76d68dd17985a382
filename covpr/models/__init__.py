"""Backbone (ResNet18), NetVLAD pooling, descriptor fusion and their composition :class:`PlaceNet`."""
