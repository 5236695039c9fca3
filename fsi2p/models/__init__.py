"""Backbones, transformer, SSM, Focus/Sweep, policy, matching, losses and the assembled model."""
