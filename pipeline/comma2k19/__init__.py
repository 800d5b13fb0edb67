"""Comma2k19: on-disk layout, segment reading and the hub, zip and folder sources."""
