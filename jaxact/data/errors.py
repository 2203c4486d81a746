"""Errors raised for bad dataset input. Every message names the file, the field or value, and what was expected."""


class DatasetError(ValueError):
    """A LeRobotDataset folder, file or value that cannot be read as LeRobot writes it."""


class FrameTimestampError(DatasetError):
    """A frame's timestamp misses every decoded video frame by more than the tolerance.

    The message names the video file, the episode, the frame, the queried time and the nearest decoded time.
    """


class DatasetWarning(UserWarning):
    """A dataset that can be read, but holds something to look at: an interrupted save, stale statistics."""
