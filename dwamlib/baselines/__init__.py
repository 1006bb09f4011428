"""Reference policies, trained and evaluated by the same data, chunking and protocol as the
DynamicWAM variants: a privileged-state ceiling, its motion-blind twin and plain image behaviour
cloning (``REFERENCES``; ``train_reference``; ``ReferencePolicy``)."""

from dwamlib.baselines.policy import ReferenceConfig, ReferencePolicy
from dwamlib.baselines.registry import REFERENCES, get_reference
from dwamlib.baselines.train import default_train_config, train_reference

__all__ = [
    "REFERENCES",
    "ReferenceConfig",
    "ReferencePolicy",
    "default_train_config",
    "get_reference",
    "train_reference",
]
