"""Simulators we did not write, as sources of RLDS datasets and as closed-loop evaluators (robosuite)."""
