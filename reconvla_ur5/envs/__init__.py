"""The task world on the twin: the move-near tasks, the shift conditions, the objects, the
scripted expert, one task episode (``TaskEnv``) and demonstration recording."""
