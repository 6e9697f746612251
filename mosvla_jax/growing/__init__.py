"""Growing a MoS-VLA's skill space past its span: new basis functions for new settings, with every old skill kept
exact (grow.py; the policy's entry point is MoSVLAPolicy.grow). Modules: demonstrations (what growing takes),
new_head (what is trained, and how), forward (the jitted forwards), grown_run (the run on disk)."""
