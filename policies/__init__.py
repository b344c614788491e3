"""Driving policies: TensorDict actor/critic modules that read the MPPReplay observation."""
