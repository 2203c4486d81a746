"""Constants and helpers shared by the hardware tests.

Replies on a loaded CI machine can take tens of milliseconds, so clients that expect answers get a generous
latency margin (only a silent servo waits it out); tests of timeouts pick their own, small margin.
"""

GENEROUS_MARGIN_S = 0.5
IDS = [1, 2, 3, 4, 5, 6]
