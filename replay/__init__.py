"""Synthetic DAIR-V2X-C scenes, DAIR-V2X-C -> MCAP converter, MCAP -> topics player, recorder, topic tools, recovery of
unfinished files. Library code only: the commands that drive them are in emiff_cli (`*_cmd.py`)."""
