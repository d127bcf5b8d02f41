"""Turning experience into weights: rollouts, the generalized policy gradient, the trainer."""
