"""SSP-Pose: category-level 9-DoF pose and size estimation with symmetry-aware shape priors.

Zhang, Di, Manhardt, Tombari, Ji, IROS 2022. ``ssp_pose.Predictor`` is the inference API (only
the encoder and the pose regression head run); the rest is imported from its own module.
"""


def __getattr__(name):  # lazy, so `import ssp_pose` does not pull in torch until needed
    if name == "Predictor":
        from ssp_pose.infer import Predictor

        return Predictor
    raise AttributeError(f"module 'ssp_pose' has no attribute {name!r}")
