"""Training: the stage schedules, their loops and checkpoints."""
