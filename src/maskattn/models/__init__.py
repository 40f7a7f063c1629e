"""Networks maskattn ships with weights: ``LearnedReconstructor``, a small VGGT-shaped model trained on the synthetic world.

Training (``python -m maskattn.models.train``) and evaluation (``python -m maskattn.models.evaluate``)
are commands; this package's import pulls torch only.
"""

from maskattn.extras import require

require("recon", "maskattn.models")  # before any import that needs the extra: one message naming it

from maskattn.models.learned import LearnedConfig, LearnedReconstructor

__all__ = ["LearnedConfig", "LearnedReconstructor"]
