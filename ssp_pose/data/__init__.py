"""The learner's data: the torch ``PoseDataset`` over the NOCS layout (ours and the public
CAMERA25/REAL275), training packs, and detector-like mask degradation. It reads what ``simdata``
writes through the contract modules (categories, camera, nocs_io) and nothing else of the generator.
"""
