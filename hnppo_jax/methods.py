"""The study's methods and what each keeps between tasks: one list that the trainer, the task protocol and the
report read. Plain data (no jax), so host-side code imports it for free."""

METHODS = ("ppo", "ppo-finetune", "ppo-stored", "hnppo-fresh", "hnppo", "hnppo-fc")
HN_METHODS = ("hnppo-fresh", "hnppo", "hnppo-fc")
FRESH_PER_TASK = ("ppo", "hnppo-fresh")  # a new agent at every task
FRESH_CRITIC = ("ppo", "hnppo-fresh", "hnppo-fc", "ppo-stored")  # a new critic at every task, by the method
FINETUNE_METHODS = ("ppo-finetune", "ppo-stored")  # one plain agent through the sequence, a copy kept per task
