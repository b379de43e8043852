"""MDP terms shared by every trainer task: rewards, terminations (pure functions of a StepView)."""
