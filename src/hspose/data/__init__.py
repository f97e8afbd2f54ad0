"""hspose.data: NOCS readers, the shared preprocessing path, datasets, augmentation and ``prepare``.

Modules: ``camera`` (intrinsics, depth decoding, back-projection), ``nocs`` (file readers),
``preprocess`` (crop → points, shared by training, evaluation and inference), ``datasets``
(training / evaluation datasets and the mixing sampler), ``augment`` (batched seeded augmentation),
``geometry`` (Umeyama, RANSAC, PnP, mesh sampling), ``prepare`` (``hspose prepare``).
Import the module you need; nothing heavy is imported here.
"""

__all__: list[str] = []
