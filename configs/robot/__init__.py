"""Robot configs (vrlpap_jax.config.RobotConfig): what a robot needs, no simulator."""
