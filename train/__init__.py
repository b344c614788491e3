"""Trainers: predictor pretraining and TorchRL policy training scripts."""
