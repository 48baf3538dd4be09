"""Built-in configs, one Python module per use; each defines get_config().

    configs.robot.<name>       robot configs (vrlpap_jax.config.RobotConfig): import no simulator
    configs.experiment.<name>  experiment configs (sim.config.ExperimentConfig): a robot config + sim + eval

Names: default (the CPU main job), tiny (CI), full (paper-sized, for a GPU).
"""

import importlib
import pkgutil


def builtin(package: str = "configs.robot") -> list[str]:
    """Names of the config modules in `package` ("configs.robot" or "configs.experiment")."""
    module = importlib.import_module(package)
    return sorted(m.name for m in pkgutil.iter_modules(module.__path__) if not m.name.startswith("_"))
