"""The learned detector split into the mesh's three stages: the LiDAR encoder's BEV features, the camera encoder's
BEV features, and the fusion head's fuser + BEV backbone + heads + decoding. Each stage takes and returns numpy, so a
service only moves arrays over Zenoh; features travel as float16.

A missing camera (dropped frame, dead encoder) is handled the way the model sees it: that camera's cells are masked
out of the lift; with no camera features at all the fusion head decodes with an all-zero camera map (LiDAR-only).
"""
from __future__ import annotations

import contextlib
from typing import Optional

import cv2
import numpy as np
import torch

from mmbev.coordinator.coordination import plan_spans, span_point_mask, window_span  # noqa: F401 (re-exported)
from mmbev.core.geometry import BevGrid
from mmbev.core.sensors import Rig

# Receptive-field radius of fuser + BEV backbone + head in BEV cells (3x3 fuser 1, stage 1 2, the stride-2 stage
# 2 x (1 + 2), the transposed conv 1, head 2: 12), rounded up: a window decoded with this margin around its cells
# gives those cells the dense decode's values.
HEAD_MARGIN_CELLS = 14
# The detection head's own receptive radius (two 3x3 convs on each branch): a head output is exact given the
# backbone features this many cells around it.
HEAD_RADIUS_CELLS = 2
# Windows covering more of the grid than this decode densely instead. With the head run only where it is pasted, a
# windowed decode costs about its cell fraction of the dense one (measured on the bench's ROI frames, one thread:
# 0.45 of the cells -> 52 of 117 ms, 0.73 -> 81 of 113 ms), so only near-total cover is cheaper dense.
SPARSE_DECODE_MAX_FRACTION = 0.9


def roi_windows(rois: np.ndarray, grid, pad_cells: int = 1) -> list:
    """The decode windows of BEV ROIs for this model (mmbev.coordinator.roi.roi_windows with its receptive-field margin)."""
    from mmbev.coordinator.roi import roi_windows as windows
    return windows(rois, grid, pad_cells=pad_cells, context_cells=HEAD_MARGIN_CELLS)


class Detector:
    """device: auto | cpu | cuda[:N]; precision: auto (fp16 on CUDA, fp32 on the CPU) | fp32 | fp16 | int8 (TensorRT
    only); backend: torch | onnxruntime | tensorrt (mmbev.model.backends: the dense subgraphs exported to ONNX once,
    into engine_dir, and run by ONNX Runtime, or by TensorRT engines it builds and caches). A backend that cannot
    run here raises backends.BackendError with the reason."""

    def __init__(self, kind: str = "fusion", weights: Optional[str] = None, threads: Optional[int] = None,
                 device: str = "cpu", precision: str = "fp32", backend: str = "torch", engine_dir: str = "",
                 gpu_memory_fraction: float = 0.0):
        from mmbev.model import backends
        from mmbev.model.weights import load_weights
        if threads:
            torch.set_num_threads(int(threads))
        self.kind = kind
        from mmbev.model.bevfusion import fold_batchnorm
        self.device = backends.resolve_device(device)
        self.precision = backends.resolve_precision(precision, self.device, backend)
        backends.share_gpu(self.device, gpu_memory_fraction)
        self.model, self.cfg = load_weights(kind, weights)
        self.model = fold_batchnorm(self.model.eval())  # inference only: BN folded into the convs
        self.backend = {"backend": "torch"}
        if backend != "torch":
            wid = backends.weights_id(weights, kind)
            self.backend = backends.attach(self.model, backend, self.device, self.precision,
                                          backends.engine_folder(engine_dir, kind, wid), kind, wid, threads or 1)
        self.model.to(self.device)
        self._amp = ((lambda: backends.autocast(self.device, self.precision)) if backend == "torch"
                     else contextlib.nullcontext)
        self.host = backends.HostBuffers(self.device)
        self._net_hw = (self.cfg.image_height, self.cfg.image_width)

    def amp(self):
        """The context every stage computes in (autocast fp16 under the torch backend's half precision)."""
        return self._amp()

    def describe(self) -> str:
        b = self.backend
        return (f"{self.kind} on {self.device}, {self.precision}, {b['backend']}"
                + (f" ({b['provider']}, {b['folder']})" if b.get("provider") else ""))

    def warm_up(self, rig: Optional[Rig] = None, rounds: int = 2) -> None:
        """Every path a stage runs live, on synthetic input of live sizes, `rounds` times, so the first real frames
        do not pay torch's first-call allocations and oneDNN's primitive creation (0.4-2 s each on a 2-core CPU
        while the other stages start too): the dense LiDAR branch on a 10-sweep-sized cloud and its span-only form;
        the camera branch dense and on shared-shape crops at both downsamples (with a rig); the dense decode fused
        (an all-zero camera map) and LiDAR-only, and the sparse decoder on windows of the sizes ROIs take."""
        from mmbev.coordinator.crops import plan_camera_crops
        rng = np.random.default_rng(0)
        n_cells, r = self.cfg.grid.size, self.cfg.grid.range_m
        n_pts = 30000
        pts = np.hstack([rng.uniform(-r, r, (n_pts, 2)), rng.uniform(-1, 2, (n_pts, 1)),
                         rng.uniform(0, 255, (n_pts, 1)), rng.uniform(0, 0.5, (n_pts, 1))]).astype(np.float32)
        c = n_cells // 2
        windows = [(c - 4, c + 4, c - 4, c + 4), (c + 10, c + 22, c - 6, c + 6), (c - 30, c - 14, c + 8, c + 24)]
        spans = [window_span(w, n_cells, HEAD_MARGIN_CELLS) for w in windows]
        for _ in range(max(1, int(rounds))):
            lidar = self.lidar_features(pts)
            self.lidar_features_spans(pts, spans)
            camera = None
            if self.uses_camera and rig is not None:
                h, w = self._net_hw
                images = {ch: np.zeros((h, w, 3), np.uint8) for ch in rig.cameras}
                camera = self.camera_features(images, rig)
                sub = Rig({ch: rig[ch] for ch in rig.cameras[:3]}, rig.vehicle)
                for down in (1, 2):
                    cp = plan_camera_crops([(w * 0.25, h * 0.3, w * 0.75, h * 0.8)] * len(sub.cameras), (h, w),
                                           self.cfg.feature_stride, down)
                    self.camera_features({ch: images[ch] for ch in sub.cameras}, sub, crop_plan=cp)
            if self.uses_camera and camera is None:  # the fusion head: features of the camera map's shape
                camera = np.zeros((self.cfg.camera_bev_channels, n_cells, n_cells), np.float16)
            self.decode(lidar, camera)
            if self.uses_camera:
                self.decode(lidar, None)  # the LiDAR-only fallback
            dec = SparseDecoder(self, lidar, camera)
            dec.add(windows)
            dec.boxes()

    @property
    def uses_camera(self) -> bool:
        return bool(self.cfg.use_camera)

    # ------------------------------------------------------------------ LiDAR encoder
    @torch.no_grad()
    def lidar_features(self, points_ego: np.ndarray) -> np.ndarray:
        """(N, 5) ego-frame x, y, z, intensity (0..255), dt -> (C, nx, ny) float16 LiDAR BEV features."""
        pts = self.host.tensor("points", np.asarray(points_ego, dtype=np.float32))
        with self.amp():
            bev = self.model.lidar_block(self.model.pillars([pts]))
        return bev[0].to(torch.float16).cpu().numpy()

    @torch.no_grad()
    def lidar_features_spans(self, points_ego: np.ndarray, spans: list,
                             keep: Optional[np.ndarray] = None) -> np.ndarray:
        """The LiDAR branch on cell spans (ex0, ex1, iy0, iy1) only (the mandatory lane): the points whose BEV cell
        lies in a span are pillarised, and the LiDAR BEV block runs on each span; everywhere else the map is zero.
        Returns (C, nx, ny) float32, for SparseDecoder over windows whose spans (window_span) these are: inside
        them it matches lidar_features up to the spans' edges (points beyond a span do not reach it)."""
        n = self.cfg.grid.size
        pts = np.ascontiguousarray(points_ego, dtype=np.float32)
        if keep is None:  # keep: the caller's span_point_mask of these points, when it has one
            keep = span_point_mask(pts, spans, self.cfg.grid)
        with self.amp():
            pillars = self.model.pillars([self.host.tensor("span_points", pts[keep])])
            out = torch.zeros((self.cfg.lidar_channels, n, n), device=self.device)
            for x0, x1, y0, y1 in spans:
                out[:, x0:x1, y0:y1] = self.model.lidar_block(pillars[:, :, x0:x1, y0:y1])[0]
        return out.float().cpu().numpy()

    # ----------------------------------------------------------------- camera encoder
    @torch.no_grad()
    def camera_features(self, images: dict, rig: Rig, crop_plan=None) -> np.ndarray:
        """images: channel -> BGR image of the calibrated view at any scale (e.g. a 1/4 JPEG decode).
        Cameras not in `images` are masked out. Returns (C, nx, ny) float16 camera BEV features."""
        if not self.uses_camera:
            raise ValueError("the LiDAR-only model has no camera branch")
        h, w = self._net_hw
        chans = rig.cameras
        imgs = np.zeros((1, len(chans), 3, h, w), dtype=np.uint8)
        cam_to_ego = np.zeros((1, len(chans), 4, 4))
        intrinsic = np.zeros((1, len(chans), 3, 3))
        transform = np.zeros((1, len(chans), 3, 3))
        present = np.zeros(len(chans), dtype=bool)
        for i, ch in enumerate(chans):
            cal = rig[ch]
            cam_to_ego[0, i] = cal.sensor_to_ego
            intrinsic[0, i] = cal.intrinsic
            s = w / float(cal.width)  # calibrated pixel -> network-input pixel (area resize of pixel centres)
            transform[0, i] = [[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]]
            img = images.get(ch)
            if img is None:
                continue
            present[i] = True
            small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            imgs[0, i] = cv2.cvtColor(small, cv2.COLOR_BGR2RGB).transpose(2, 0, 1)
        m, dev = self.model, self.device
        images_t = self.host.tensor("images", imgs)
        with self.amp():
            if crop_plan is None:
                feats, mask = m.camera_dense(images_t)
            else:
                feats, mask = m.camera_sparse(images_t, crop_plan)
            if mask is None:
                fh, fw = feats.shape[-2:]
                mask = torch.ones((1, len(chans), fh, fw), dtype=torch.bool, device=dev)
            mask = mask & torch.from_numpy(present).to(dev).view(1, -1, 1, 1)
            calib = [torch.from_numpy(a).float().to(dev) for a in (cam_to_ego, intrinsic, transform)]
            bev, _ = m.view_transform(feats, *calib, mask)
        return bev[0].to(torch.float16).cpu().numpy()

    # -------------------------------------------------------------------- fusion head
    def _maps(self, lidar_bev: np.ndarray, camera_bev: Optional[np.ndarray]) -> list:
        maps = [self.host.tensor("lidar_bev", np.asarray(lidar_bev, dtype=np.float32))[None]]
        if self.uses_camera:
            if camera_bev is None:
                camera = torch.zeros((1, self.cfg.camera_bev_channels, *maps[0].shape[-2:]), device=self.device)
            else:
                camera = self.host.tensor("camera_bev", np.asarray(camera_bev, dtype=np.float32))[None]
            maps.insert(0, camera)
        return maps

    def decode_windows(self, lidar_bev: np.ndarray, camera_bev: Optional[np.ndarray], windows: list,
                       score_threshold: float = 0.2, top_k: int = 100) -> tuple[list, float]:
        """Sparse decode of the cell windows (ix0, ix1, iy0, iy1) of roi_windows in one go: (boxes, fraction of
        the grid's cells computed). See SparseDecoder for the staged form (mandatory windows first)."""
        dec = SparseDecoder(self, lidar_bev, camera_bev)
        dec.add(windows)
        return dec.boxes(score_threshold, top_k), dec.fraction

    @torch.no_grad()
    def decode(self, lidar_bev: np.ndarray, camera_bev: Optional[np.ndarray] = None, score_threshold: float = 0.2,
               top_k: int = 100) -> list:
        """BEV features -> boxes (Box3D, ego frame; velocity in ego axes). camera_bev None -> LiDAR-only decode."""
        from mmbev.model.targets import decode, to_box3d
        m = self.model
        with self.amp():
            out = m.head_outputs(m.bev_features(self._maps(lidar_bev, camera_bev)))
        boxes, scores, labels = decode(out, self.cfg.grid, top_k=top_k, score_threshold=score_threshold)[0]
        return to_box3d(boxes, scores, labels)


class SparseDecoder:
    """One frame's sparse decode, in stages. add(windows) runs the fuser, BEV backbone and heads on those cell
    windows (ix0, ix1, iy0, iy1) only, each with context_cells of context, into one output map shared by every
    stage (background everywhere no window reached); boxes() decodes what has been added so far, keeping the boxes
    inside the windows. Mandatory first is add(mandatory windows), boxes(), add(the other windows), boxes(): no
    cell is computed twice except where windows of the two stages overlap. When the windows added would cover more
    than SPARSE_DECODE_MAX_FRACTION of the grid, or add_dense() is called, the whole grid is decoded once (cheaper)
    and every later stage reuses it."""

    def __init__(self, detector: "Detector", lidar_bev: np.ndarray, camera_bev: Optional[np.ndarray],
                 context_cells: int = HEAD_MARGIN_CELLS):
        """context_cells: the context decoded around each window (HEAD_MARGIN_CELLS: exactly the dense values
        inside the windows; fewer: cheaper, approximate near the edges; config pipeline.decode_context_cells)."""
        self.det = detector
        self.context_cells = int(context_cells)
        self.n = detector.cfg.grid.size
        self.maps = detector._maps(lidar_bev, camera_bev)
        self.out: Optional[dict] = None
        self.windows: list = []
        self.cells = 0
        self.dense = False

    @property
    def fraction(self) -> float:
        """Share of the grid's cells computed so far (1.0 once decoded densely)."""
        return 1.0 if self.dense else self.cells / float(self.n * self.n)

    def _span(self, w) -> tuple:
        return window_span(w, self.n, self.context_cells)

    @torch.no_grad()
    def add_dense(self) -> None:
        if not self.dense:
            m = self.det.model
            with self.det.amp():
                self.out = m.head_outputs(m.bev_features(self.maps))
            self.dense = True

    @torch.no_grad()
    def add(self, windows: list) -> None:
        windows = [tuple(int(v) for v in w) for w in windows]
        self.windows += windows
        if self.dense or not windows:
            return
        spans = [self._span(w) for w in windows]
        cells = sum((ex1 - ex0) * (ey1 - ey0) for ex0, ex1, ey0, ey1 in spans)
        if (self.cells + cells) / float(self.n * self.n) > SPARSE_DECODE_MAX_FRACTION:
            self.add_dense()
            return
        m = self.det.model
        r = HEAD_RADIUS_CELLS
        for (x0, x1, y0, y1), (ex0, ex1, ey0, ey1) in zip(windows, spans):
            with self.det.amp():
                feats = m.bev_features([t[:, :, ex0:ex1, ey0:ey1] for t in self.maps])
            # paste one ring of context cells beyond the window too, so peak finding (3x3 max) at the window's
            # edge sees its real neighbours; boxes are then kept only inside the windows themselves
            px0, px1, py0, py1 = max(ex0, x0 - 1), min(ex1, x1 + 1), max(ey0, y0 - 1), min(ey1, y1 + 1)
            # the head only where it is pasted, plus its own receptive radius: the context cells feed the
            # backbone, but their head outputs would be thrown away (the head is ~40% of the decode per cell)
            hx0, hx1, hy0, hy1 = max(ex0, px0 - r), min(ex1, px1 + r), max(ey0, py0 - r), min(ey1, py1 + r)
            with self.det.amp():
                part = m.head_outputs(feats[:, :, hx0 - ex0:hx1 - ex0, hy0 - ey0:hy1 - ey0])
            if self.out is None:  # background everywhere the windows do not reach
                self.out = {k: torch.zeros((1, v.shape[1], self.n, self.n), device=v.device) for k, v in part.items()}
                self.out["heatmap"].fill_(-30.0)
            for k, v in part.items():
                self.out[k][:, :, px0:px1, py0:py1] = v[:, :, px0 - hx0:px1 - hx0, py0 - hy0:py1 - hy0]
        self.cells += cells

    def _decode_windows(self, grid, top_k: int, score_threshold: float):
        """decode() over the square crop of the output that holds every window (peak finding and top-k over the
        windows' region, not the whole grid: the same peaks, since the background outside scores nothing)."""
        from mmbev.model.targets import decode
        n = self.n
        x0 = max(0, min(w[0] for w in self.windows) - 2)
        x1 = min(n, max(w[1] for w in self.windows) + 2)
        y0 = max(0, min(w[2] for w in self.windows) - 2)
        y1 = min(n, max(w[3] for w in self.windows) + 2)
        side = max(x1 - x0, y1 - y0)
        sx, sy = _square_crop(x0, x1, side, n), _square_crop(y0, y1, side, n)
        crop = {k: v[:, :, sx:sx + side, sy:sy + side] for k, v in self.out.items()}
        # decode maps cell (ix, iy) to ix * cell - range: a crop starting at (sx, sy) is a grid whose range is
        # shifted by sx cells in x; y is shifted back by (sy - sx) cells after
        local = BevGrid(cell_m=grid.cell_m, range_m=grid.range_m - sx * grid.cell_m)
        boxes, scores, labels = decode(crop, local, top_k=top_k, score_threshold=score_threshold)[0]
        if len(boxes):
            boxes = boxes.copy()
            boxes[:, 1] += (sy - sx) * grid.cell_m
        return boxes, scores, labels

    @torch.no_grad()
    def boxes(self, score_threshold: float = 0.2, top_k: int = 100) -> list:
        """Boxes (Box3D, ego frame) of everything added so far: inside the windows, or anywhere once dense."""
        from mmbev.model.targets import decode, to_box3d
        if self.out is None:
            return []
        grid = self.det.cfg.grid
        if self.dense:
            boxes, scores, labels = decode(self.out, grid, top_k=top_k, score_threshold=score_threshold)[0]
        else:
            boxes, scores, labels = self._decode_windows(grid, top_k, score_threshold)
        if len(boxes) and not self.dense:
            ij = grid.to_cell(boxes[:, :2])
            keep = np.zeros(len(boxes), dtype=bool)
            for x0, x1, y0, y1 in self.windows:
                keep |= (ij[:, 0] >= x0) & (ij[:, 0] < x1) & (ij[:, 1] >= y0) & (ij[:, 1] < y1)
            boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        return to_box3d(boxes, scores, labels)


def _square_crop(lo: int, hi: int, side: int, n: int) -> int:
    """Start of a side-long crop of [0, n) that holds [lo, hi)."""
    return int(min(max(0, lo - (side - (hi - lo)) // 2), n - side))
