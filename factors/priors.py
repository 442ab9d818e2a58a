"""Priors on the first attitude: a two-vector (TRIAD) solution when a second vector exists, otherwise
a single-vector alignment with a wide prior about the field axis (the weak axis, reported). The
attitude determination itself (TRIAD, Wahba, the single-vector alignment, the weak-axis covariance) is
plain numpy in ``fusion.attitude``, which the filters without gtsam use too.

The prior is a ``PriorFactorRot3`` whose covariance is given about the REFERENCE axes and converted
into GTSAM's body-tangent space: Sigma_body = R^T Sigma_ref R.
"""
from __future__ import annotations

import gtsam
import numpy as np

# fusion/estimators/graph.py (rewritten on another branch this round) still calls these as priors.*: the
# merge points it at fusion.attitude and deletes this line
from fusion.attitude import align_single_vector, triad, wahba_svd, weak_axis_covariance  # noqa: F401


def attitude_prior_factor(key_R: int, R_ref_body: np.ndarray, cov_ref_rad2: np.ndarray) -> gtsam.PriorFactorRot3:
    """PriorFactorRot3 with a covariance given about the reference axes."""
    cov_body = R_ref_body.T @ cov_ref_rad2 @ R_ref_body
    cov_body = 0.5 * (cov_body + cov_body.T)
    return gtsam.PriorFactorRot3(key_R, gtsam.Rot3(R_ref_body), gtsam.noiseModel.Gaussian.Covariance(cov_body))
