"""kalm_cell: the cell around the method: CLI, launcher, bridges (MuJoCo / Franka), safety, executive."""
