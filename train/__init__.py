"""Entry points: the CLI, pretraining, few-shot adaptation, online RL, experiments."""
