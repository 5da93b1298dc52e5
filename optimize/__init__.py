"""Torch-side stages: teacher training, knowledge distillation, structured pruning."""
