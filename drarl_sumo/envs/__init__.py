"""Gymnasium environments: random traffic (pretraining) and, later, the imagination envs."""
