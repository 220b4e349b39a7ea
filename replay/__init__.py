"""Synthetic DAIR-V2X-C scenes, DAIR-V2X-C -> MCAP converter, MCAP -> topics player, topic tools."""
