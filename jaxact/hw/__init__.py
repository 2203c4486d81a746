"""The hardware side: policy export, the Feetech STS3215 bus, the real-time loop, recording."""
