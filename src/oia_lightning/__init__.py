"""oia-lightning: explainable object-induced action decisions on BDD-OIA."""

import os

# albumentations checks for updates over the network on import unless told not to.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
# OpenMP threads sleep while they wait instead of spinning in the time of other processes'
# threads (see oia_lightning.runtime.threads); read when torch loads, so set before it is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
