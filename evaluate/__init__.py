"""Evaluation: rollouts of trained policies in the real envs, raw per-episode reward and cost."""
