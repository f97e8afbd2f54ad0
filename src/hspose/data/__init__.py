"""hspose.data: NOCS readers, the shared preprocessing path, datasets, augmentation and ``prepare``.

Modules: ``layout`` (where every file of a NOCS root lives), ``camera`` (intrinsics, depth
decoding, back-projection), ``nocs`` (file readers, and ``write_label``), ``preprocess`` (crop →
points, shared by training, evaluation and inference), ``index`` (the (frame, instance) index and
its cache), ``datasets`` (training datasets and the index rule; re-exports the sampler and the
evaluation frames), ``samplers`` (the mixing sampler), ``eval_frames`` (evaluation frames),
``augment`` (batched seeded augmentation), ``geometry`` (Umeyama, RANSAC, PnP, mesh sampling),
``prepare`` (``hspose prepare``).
Import the module you need; nothing heavy is imported here.
"""

__all__: list[str] = []
