"""Rigid transforms, camera projection and the one box layout of the project (boxes.py)."""
