"""The hardware side of jaxact: policy export, the Feetech STS3215 bus, the real-time loop, recording.

Not written yet: this package holds no code so far (the data, models and sim packages come first).
"""
