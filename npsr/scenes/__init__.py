"""Scenes too large for one grid: the window plan and the sliding-window reconstruction."""
