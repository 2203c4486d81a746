"""LeRobotDataset I/O (v3.0 and v2.1), the v3.0 writer and the streaming training loader."""
