"""dm_control tasks of the paper: valve, cube, handwriting, baoding (one module a task)."""
