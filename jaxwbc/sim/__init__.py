"""Closed-loop simulation: MuJoCo model, plants, operator, scenarios."""
