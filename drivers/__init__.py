"""Anchor-hub driver: protocol v1 frames, stream decoding, ranges, serial transport."""
