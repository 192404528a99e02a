"""TorchRL SAC: agent factory, training loop, checkpoints, policies, evaluation."""
