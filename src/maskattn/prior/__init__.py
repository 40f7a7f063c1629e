"""Module A: the interaction-aware dynamic prior D_t, its evaluation masks, onsets, prompts and mask I/O.

Example::

    >>> import numpy as np
    >>> from maskattn.prior import dynamic_prior
    >>> hand = np.zeros((2, 2), bool); hand[0, 0] = True
    >>> dynamic_prior({0: {1: hand}}, hands={1}, onsets={}).shape
    (1, 2, 2)
"""

from maskattn.extras import require

require("recon", "maskattn.prior")  # before any import that needs the extra: one message naming it

from maskattn.prior.activation import MODES, normalise_onsets
from maskattn.prior.dynamic import dynamic_prior, evaluation_masks, keep_near_hand, near_hand_region
from maskattn.prior.instances import InstanceMasks, as_instances
from maskattn.prior.prompts import to_sam2_calls, to_sam3_requests, validate_prompts
from maskattn.prior.spo import MOTION_PREDICATES, onsets_from_spo

__all__ = ["dynamic_prior", "evaluation_masks", "InstanceMasks", "as_instances", "MODES", "normalise_onsets",
           "near_hand_region", "keep_near_hand", "onsets_from_spo", "MOTION_PREDICATES", "validate_prompts",
           "to_sam2_calls", "to_sam3_requests"]
