"""Where `predict-all` reads its frames: an SLP-layout root, or a folder of RGB and depth pairs.

A source has `ids` (one string per frame, in a fixed order), `load(i) -> (rgbd [H, W, 4], K
[3, 3])` (which raises `FileNotFoundError` or `ValueError` for a missing or corrupt frame: the
run reports it and goes on), `load_raw(i) -> (rgb [H, W, 3] uint8, depth [H, W], divisor, K)`
(the same frame before its conversion to floats: `rgbd` is `rgb / 255` and `depth / divisor`
metres, so that `predict-all` converts on the device), and `truth(i)`: the frame's labels as `data.frames.label_row`
gives them (2D joints, cover, and the 3D truth of synthetic frames), or None.

- `SLPSource(root, lab, subjects, covers)`: real SLP or `patient-jax synth-slp`; ids
  `danaLab/00001/uncover/000001`.
- `FolderSource(folder, intrinsics)`: `FOLDER/rgb/NAME.(png|jpg)` and
  `FOLDER/depth/NAME.(png|npy)` (16-bit PNG in mm, or `.npy` in metres or mm: `read_depth`),
  RGB registered to the depth frame; the depth camera's K from `intrinsics` or
  `FOLDER/intrinsics.(txt|npy)`. Every name in either folder is a frame: one without its
  partner fails with the missing file named. Ids are the names.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from data_synth.slp_layout import COVERS
import cv2

from patient_jax.data.frames import example_K, example_rgbd, label_row, read_depth, read_intrinsics, read_rgbd
from patient_jax.data.readers import SLPDataset

__all__ = ["SLPSource", "FolderSource", "open_source"]

RGB_EXT = (".png", ".jpg", ".jpeg")
DEPTH_EXT = (".png", ".npy")


class SLPSource:
    """The frames of an SLP-layout root (module docstring)."""

    def __init__(self, root, lab: str = "danaLab", subjects=None, covers=COVERS):
        self.ds = SLPDataset(root, split="all", covers=tuple(covers), lab=lab, subjects=subjects)
        if len(self.ds) == 0:
            raise FileNotFoundError(f"predict-all: no frames under {root}/{lab} (subjects {subjects or 'all'})")
        self.ids = [f"{lab}/{s:05d}/{c}/{f:06d}" for s, c, f in self.ds.index]
        self.description = f"SLP layout {root} ({lab}, {len(self.ds.subjects)} subjects, covers {', '.join(covers)})"

    def __len__(self) -> int:
        return len(self.ids)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return example_rgbd(self.ds[i])

    def load_raw(self, i: int):
        ex = self.ds[i]
        return ex["rgb"], ex["depth"], 1.0, example_K(ex)

    def truth(self, i: int) -> dict | None:
        return label_row(self.ds.labels(i))


class FolderSource:
    """RGB and depth pairs in a folder (module docstring)."""

    def __init__(self, folder, intrinsics=None):
        folder = Path(folder)
        rgb_dir, depth_dir = folder / "rgb", folder / "depth"
        if not (rgb_dir.is_dir() and depth_dir.is_dir()):
            raise FileNotFoundError(f"predict-all: {folder} needs rgb/ and depth/ folders (NAME.png in each)")
        if intrinsics is None:
            found = [folder / f"intrinsics{e}" for e in (".txt", ".npy") if (folder / f"intrinsics{e}").is_file()]
            if not found:
                raise FileNotFoundError(f"predict-all: no intrinsics for {folder}: give --intrinsics FILE or put "
                                        f"the depth camera's 3 x 3 K in {folder}/intrinsics.txt (9 numbers)")
            intrinsics = found[0]
        self.K = read_intrinsics(intrinsics)
        self.rgb = {p.stem: p for p in sorted(rgb_dir.iterdir()) if p.suffix.lower() in RGB_EXT}
        self.depth = {p.stem: p for p in sorted(depth_dir.iterdir()) if p.suffix.lower() in DEPTH_EXT}
        self.ids = sorted(set(self.rgb) | set(self.depth))
        if not self.ids:
            raise FileNotFoundError(f"predict-all: no images in {rgb_dir} or {depth_dir} "
                                    f"(RGB {', '.join(RGB_EXT)}; depth {', '.join(DEPTH_EXT)})")
        self.folder = folder
        self.description = f"folder {folder} ({len(self.ids)} frames)"

    def __len__(self) -> int:
        return len(self.ids)

    def _pair(self, i: int) -> tuple[Path, Path]:
        name = self.ids[i]
        if name not in self.depth:
            raise FileNotFoundError(f"no depth for {name}: expected {self.folder}/depth/{name}.png or .npy")
        if name not in self.rgb:
            raise FileNotFoundError(f"no RGB for {name}: expected {self.folder}/rgb/{name}.png")
        return self.rgb[name], self.depth[name]

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        rgbd, _ = read_rgbd(*self._pair(i))
        return rgbd, self.K.copy()

    def load_raw(self, i: int):
        rp, dp = self._pair(i)
        if dp.suffix.lower() == ".png":  # 16-bit millimetres, as read_depth reads them
            depth, div = cv2.imread(str(dp), cv2.IMREAD_UNCHANGED), 1000.0
            if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
                raise ValueError(f"depth {dp}: expected a single-channel 16-bit PNG in millimetres")
        else:
            depth, div = read_depth(dp), 1.0
        img = cv2.imread(str(rp), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot read the RGB image {rp}")
        if img.shape[:2] != depth.shape:
            raise ValueError(f"the RGB image {rp} is {img.shape[1]} x {img.shape[0]} px but the depth is "
                             f"{depth.shape[1]} x {depth.shape[0]}: predict needs RGB registered to the depth frame")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), depth, div, self.K.copy()

    def truth(self, i: int) -> dict | None:
        return None


def open_source(slp=None, folder=None, lab: str = "danaLab", subjects=None, covers=COVERS, intrinsics=None):
    """`SLPSource` for `slp`, `FolderSource` for `folder` (exactly one)."""
    if bool(slp) == bool(folder):
        raise ValueError("predict-all: give either --slp ROOT (an SLP layout) or --folder DIR (rgb/ and depth/ pairs)")
    if slp:
        return SLPSource(slp, lab, subjects, covers)
    return FolderSource(folder, intrinsics)
