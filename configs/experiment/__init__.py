"""Experiment configs (sim.config.ExperimentConfig): a robot config of configs.robot plus sim and eval."""
