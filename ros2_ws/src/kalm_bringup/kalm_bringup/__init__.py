"""Executables, launch files and parameters of the KALM cell graph (the code lives in the kalm_* packages)."""
