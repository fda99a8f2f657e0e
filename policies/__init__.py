"""The brains: actor and critics, SAC/DDPG learners, training, evaluation, the planner."""
