"""Data: the SLP and depth-folder readers (`data.readers`), input frames (`data.frames`),
the networks' input normalisation (`data.inputs`), augmentations (`data.augment`) and the
training loop's data sources (`data.pipeline`). Import the submodules; this package imports
nothing itself, so that `models` can take `data.augment` without OpenCV or SciPy."""
