"""The skill executive: detect -> sample -> feasibility -> approach -> execute, the only commander of motion."""
