"""A compact BEVFusion-style detector, one class per pipeline stage (DESIGN section 4). Plain PyTorch, no custom ops.

    images (B, N=6, 3, H, W) ─▶ CameraBackbone ─▶ CameraNeck ─▶ DepthNet ─▶ LiftSplat ──────▶ camera BEV ┐
                                (dense, or the shared-shape ROI crops of sparse.CropPlan pasted on a canvas) │
    points [(P_b, 5) ego] ───▶ PillarEncoder (dynamic pillars, PFN, scatter-max) ─▶ LidarBevEncoder ▶ LiDAR BEV ┤
                                                                         ConvFuser ─▶ BevBackbone ─▶ CenterHead

Conventions (the whole model package):
- Everything geometric is in the EGO frame (x forward, y left, z up, ground near z = 0). Points arrive ego-frame
  as (x, y, z, intensity, dt), dt <= 0 the sweep age in seconds (mmbev.stages.sync.bundle.compensate_sweeps, then lidar->ego).
- BEV tensors are (B, C, nx, ny): dim -2 indexes x, dim -1 indexes y, cell (ix, iy) covers
  [-range + ix*cell, -range + (ix+1)*cell) in x, the same in y (mmbev.core.geometry.BevGrid.to_cell).
- Pixels: the convention of the calibrated intrinsic (pixel (0, 0)'s centre at (0, 0)). A camera's
  `image_transform` (3x3 affine) maps original-image pixels to the pixels of the tensor the backbone sees
  (resize, crop, downsample); a feature cell j at stride s sits at input pixel j*s + (s - 1)/2. Keeping every
  resize and crop in that one matrix is what keeps the lifted geometry exact on crops.

Default sizes (chosen for 2 CPU cores, see bench.py for the measured latencies): 256x144 per camera (1600x900
scaled by 0.16), features at stride 8 (32x18), 32 depth bins of 1.6 m from 1 m, BEV +-51.2 m at 0.8 m (128x128).
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from mmbev.config.schema import NetworkConfig
from mmbev.core.classes import CLASSES

HEAD_CHANNELS = {"heatmap": len(CLASSES), "offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
POINT_FEATURES = 5  # x, y, z, intensity, dt


def conv_bn(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


@torch.no_grad()
def fold_batchnorm(model: nn.Module) -> nn.Module:
    """For inference (eval mode) only: every BatchNorm that directly follows a Conv2d, ConvTranspose2d or Linear in
    an nn.Sequential is folded into that layer's weight and bias and replaced by Identity — the same outputs up to
    float rounding, one op less per layer (on the mandatory lane's small windows the BN calls were ~15% of the
    step). In place; returns the model. Training keeps the unfolded model (the BNs' statistics still learn)."""
    for seq in model.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        for i in range(len(seq) - 1):
            layer, bn = seq[i], seq[i + 1]
            if not isinstance(bn, (nn.BatchNorm1d, nn.BatchNorm2d)) or not bn.track_running_stats:
                continue
            if isinstance(layer, (nn.Conv2d, nn.Linear)):
                axis = 0  # weight (out, in, ...)
            elif isinstance(layer, nn.ConvTranspose2d) and layer.groups == 1:
                axis = 1  # weight (in, out, kh, kw)
            else:
                continue
            scale = torch.rsqrt(bn.running_var + bn.eps)
            shift = -bn.running_mean * scale
            if bn.affine:
                scale, shift = scale * bn.weight, shift * bn.weight + bn.bias
            shape = [1] * layer.weight.ndim
            shape[axis] = -1
            layer.weight.mul_(scale.view(shape))
            bias = layer.bias if layer.bias is not None else torch.zeros_like(scale)
            layer.bias = nn.Parameter(bias * scale + shift)
            seq[i + 1] = nn.Identity()
    return model


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs and a projection shortcut when the shape changes)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = conv_bn(c_in, c_out, 3, stride)
        self.conv2 = nn.Sequential(nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out))
        self.shortcut = (nn.Identity() if stride == 1 and c_in == c_out else
                         nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)))

    def forward(self, x):
        return F.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


# ---------------------------------------------------------------------------------------------- camera branch
class CameraBackbone(nn.Module):
    """A small ResNet: stride 2 stem, then blocks to strides 4, 8, 16. Returns the stride-8 and stride-16 maps."""

    def __init__(self):
        super().__init__()
        self.stem = conv_bn(3, 16, 3, 2)
        self.layer1 = BasicBlock(16, 32, 2)
        self.layer2 = BasicBlock(32, 64, 2)
        self.layer3 = BasicBlock(64, 128, 2)

    def forward(self, x):
        c8 = self.layer2(self.layer1(self.stem(x)))
        return c8, self.layer3(c8)


class CameraNeck(nn.Module):
    """FPN-lite: the stride-16 map upsampled onto the stride-8 map (or the stride-8 map pooled onto stride 16)."""

    def __init__(self, out_channels: int, stride: int):
        super().__init__()
        self.stride = stride
        self.lateral8 = nn.Conv2d(64, out_channels, 1)
        self.lateral16 = nn.Conv2d(128, out_channels, 1)
        self.fuse = conv_bn(out_channels, out_channels)

    def forward(self, c8, c16):
        if self.stride == 8:
            x = self.lateral8(c8) + F.interpolate(self.lateral16(c16), size=c8.shape[-2:], mode="nearest")
        else:
            x = F.avg_pool2d(self.lateral8(c8), 2) + self.lateral16(c16)
        return self.fuse(x)


class DepthNet(nn.Module):
    """Per-pixel depth-bin logits and context features (the 'lift' of LSS)."""

    def __init__(self, c_in: int, depth_bins: int, context_channels: int):
        super().__init__()
        self.depth_bins = depth_bins
        self.body = conv_bn(c_in, c_in)
        self.out = nn.Conv2d(c_in, depth_bins + context_channels, 1)

    def forward(self, x):
        return self.out(self.body(x))  # (., D + C, h, w): depth logits first, then context


def bev_pool(features: torch.Tensor, cell_index: torch.Tensor, num_cells: int) -> torch.Tensor:
    """Sum the (P, C) features of points into their cells (P,) -> (num_cells, C). The fast path: one index_add_."""
    out = features.new_zeros((num_cells, features.shape[1]))
    return out.index_add_(0, cell_index, features)


def bev_pool_reference(features: torch.Tensor, cell_index: torch.Tensor, num_cells: int) -> torch.Tensor:
    """The same sum, written plainly (a loop over occupied cells), to check bev_pool against. Slow; tests only."""
    rows = [features.new_zeros(features.shape[1]) for _ in range(num_cells)]
    for cell in torch.unique(cell_index).tolist():
        rows[cell] = features[cell_index == cell].sum(dim=0)
    return torch.stack(rows) if rows else features.new_zeros((0, features.shape[1]))


class LiftSplat(nn.Module):
    """LSS view transform: frustum points of every feature cell and depth bin, lifted to the ego frame with each
    camera's calibration and image transform, weighted by depth probability x context, sum-pooled into BEV."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("depth_values", torch.tensor(cfg.depth_bin_centers(), dtype=torch.float32),
                             persistent=False)

    def frustum(self, feat_h: int, feat_w: int, stride: int) -> torch.Tensor:
        """(D, h, w, 3): input-image pixel (u, v) of each feature cell centre and the depth of each bin."""
        d = self.depth_values
        v = torch.arange(feat_h, dtype=torch.float32, device=d.device) * stride + (stride - 1) / 2.0
        u = torch.arange(feat_w, dtype=torch.float32, device=d.device) * stride + (stride - 1) / 2.0
        dd, vv, uu = torch.meshgrid(d, v, u, indexing="ij")
        return torch.stack([uu, vv, dd], dim=-1)

    @staticmethod
    def geometry(frustum: torch.Tensor, cam_to_ego: torch.Tensor, intrinsic: torch.Tensor,
                 image_transform: torch.Tensor) -> torch.Tensor:
        """Ego-frame points (B, N, D, h, w, 3) of the frustum; matrices are (B, N, 4|3, 4|3)."""
        b, n = cam_to_ego.shape[:2]
        uvd = frustum.reshape(1, 1, -1, 3)
        uv1 = torch.cat([uvd[..., :2], torch.ones_like(uvd[..., :1])], dim=-1)
        pix = uv1 @ torch.linalg.inv(image_transform).transpose(-1, -2)  # back to original-image pixels
        rays = pix @ torch.linalg.inv(intrinsic).transpose(-1, -2)  # z = 1 camera rays
        cam = rays * uvd[..., 2:3]
        ego = cam @ cam_to_ego[..., :3, :3].transpose(-1, -2) + cam_to_ego[..., None, :3, 3]
        return ego.reshape(b, n, *frustum.shape)

    GEOMETRY_CACHE = 8  # calibrations kept (a rig's sub-rigs of ROI cameras, at inference only)

    def _geometry_cached(self, h: int, w: int, stride: int, cam_to_ego, intrinsic, image_transform) -> torch.Tensor:
        """geometry() of the canvas, memoised at inference on the calibration's values: a rig's cameras do not move,
        so every frame of a sub-rig lifts through the same frustum points (the matmuls and inverses were a fixed
        share of every sparse camera pass, whatever its crop)."""
        if self.training or torch.is_grad_enabled() or torch.jit.is_tracing():
            return self.geometry(self.frustum(h, w, stride), cam_to_ego, intrinsic, image_transform)
        key = (h, w, stride, str(cam_to_ego.device), *(t.detach().cpu().numpy().tobytes()
                                                       for t in (cam_to_ego, intrinsic, image_transform)))
        cache = self.__dict__.setdefault("_geom_cache", OrderedDict())
        geom = cache.get(key)
        if geom is None:
            geom = self.geometry(self.frustum(h, w, stride), cam_to_ego, intrinsic, image_transform)
            cache[key] = geom
            while len(cache) > self.GEOMETRY_CACHE:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return geom

    def cell_index(self, points: torch.Tensor, batch_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flattened BEV cell (b * nx*ny + ix*ny + iy) of (P, 3) ego points and the mask of points inside the grid."""
        g = self.cfg.grid
        n = g.size
        ix = torch.floor((points[:, 0] + g.range_m) / g.cell_m).long()
        iy = torch.floor((points[:, 1] + g.range_m) / g.cell_m).long()
        inside = ((ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
                  & (points[:, 2] >= self.cfg.z_min_m) & (points[:, 2] < self.cfg.z_max_m))
        return batch_index * n * n + ix * n + iy, inside

    def forward(self, depth_and_context: torch.Tensor, cam_to_ego, intrinsic, image_transform,
                pixel_mask: Optional[torch.Tensor] = None, pool=bev_pool):
        """depth_and_context (B, N, D + C, h, w) from DepthNet -> (camera BEV (B, C, nx, ny), depth logits).

        pixel_mask (B, N, h, w) bool: only these feature cells are lifted (the sparse path's ROI mask), so cells
        that held no real features contribute nothing, and cost nothing. Always fp32, also under fp16 autocast:
        the geometry's matmuls would put points 50 m out on a 3 cm fp16 grid, and the sum-pool adds thousands of
        terms per cell."""
        with torch.autocast(device_type=depth_and_context.device.type, enabled=False):
            return self._lift_splat(depth_and_context.float(), cam_to_ego.float(), intrinsic.float(),
                                    image_transform.float(), pixel_mask, pool)

    def _lift_splat(self, depth_and_context, cam_to_ego, intrinsic, image_transform, pixel_mask, pool):
        b, n, _, h, w = depth_and_context.shape
        d = self.cfg.depth_bins
        depth_logits = depth_and_context[:, :, :d]
        context = depth_and_context[:, :, d:]
        stride = self.cfg.feature_stride  # the canvas is always at the feature stride, crops included
        geom = self._geometry_cached(h, w, stride, cam_to_ego, intrinsic, image_transform)
        # Per feature cell: its D frustum points, its depth distribution and its context vector.
        geom = geom.permute(0, 1, 3, 4, 2, 5)  # (B, N, h, w, D, 3)
        prob = depth_logits.softmax(dim=2).permute(0, 1, 3, 4, 2)  # (B, N, h, w, D)
        ctx = context.permute(0, 1, 3, 4, 2)  # (B, N, h, w, C)
        batch_index = torch.arange(b, device=geom.device).view(b, 1, 1, 1).expand(b, n, h, w)
        if pixel_mask is None:
            geom, prob, ctx, batch_index = geom.flatten(0, 3), prob.flatten(0, 3), ctx.flatten(0, 3), batch_index.flatten()
        else:
            keep = pixel_mask.bool()
            geom, prob, ctx, batch_index = geom[keep], prob[keep], ctx[keep], batch_index[keep]
        # LSS's lift: the outer product of depth probability and context, (Q, D, C) for the Q kept cells.
        lifted = prob.unsqueeze(-1) * ctx.unsqueeze(1)
        cells, inside = self.cell_index(geom.reshape(-1, 3), batch_index.repeat_interleave(d))
        cells, feats = cells[inside], lifted.reshape(-1, lifted.shape[-1])[inside]
        size = self.cfg.grid.size
        bev = pool(feats, cells, b * size * size)
        return bev.view(b, size, size, -1).permute(0, 3, 1, 2).contiguous(), depth_logits


# ----------------------------------------------------------------------------------------------- LiDAR branch
class PillarEncoder(nn.Module):
    """Dynamic pillars (no point cap, no pillar cap): each point gets its offsets to the pillar's point mean and
    the pillar centre, one PFN layer (linear + BN + ReLU), then scatter-max (or mean) per pillar, scattered to
    the dense BEV grid. Points outside the grid or the z band are dropped."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        self.cfg = cfg
        self.pfn = nn.Sequential(nn.Linear(POINT_FEATURES + 5, cfg.lidar_channels, bias=False),
                                 nn.BatchNorm1d(cfg.lidar_channels), nn.ReLU(inplace=True))
        self.engines: dict = {}  # the BEVFusion's (shared): an exported "pfn" replaces self.pfn (model.backends)

    def voxelize(self, points: Sequence[torch.Tensor]):
        """-> point features (P, 5), pillar id of each point (P,) (compact 0..M-1), flattened cell of each
        pillar (M,) in b * nx*ny + ix*ny + iy."""
        g = self.cfg.grid
        n = g.size
        kept, cells = [], []
        for b, p in enumerate(points):
            if p.ndim != 2 or p.shape[1] != POINT_FEATURES:
                raise ValueError(f"points[{b}] must be (P, {POINT_FEATURES}) x,y,z,intensity,dt; got {tuple(p.shape)}")
            ix = torch.floor((p[:, 0] + g.range_m) / g.cell_m).long()
            iy = torch.floor((p[:, 1] + g.range_m) / g.cell_m).long()
            ok = ((ix >= 0) & (ix < n) & (iy >= 0) & (iy < n) & (p[:, 2] >= self.cfg.z_min_m)
                  & (p[:, 2] < self.cfg.z_max_m) & torch.isfinite(p).all(dim=1))
            kept.append(p[ok])
            cells.append(b * n * n + ix[ok] * n + iy[ok])
        pts = torch.cat(kept) if kept else torch.zeros((0, POINT_FEATURES))
        cell = torch.cat(cells) if cells else torch.zeros(0, dtype=torch.long)
        pillar_cells, pillar_of_point = torch.unique(cell, return_inverse=True)
        return pts, pillar_of_point, pillar_cells

    def forward(self, points: Sequence[torch.Tensor]) -> torch.Tensor:
        g = self.cfg.grid
        n = g.size
        batch = len(points)
        pts, pillar_of_point, pillar_cells = self.voxelize(points)
        m = len(pillar_cells)
        c = self.cfg.lidar_channels
        # channel-major from the start: (c, cells) filled column-wise, so the (batch, c, nx, ny) map needs no
        # transposing copy of the whole grid for one sample (the mandatory lane's windows pay it on every sweep)
        pts = pts.float()  # voxelization and the scatter stay fp32 under autocast
        dense = pts.new_zeros((c, batch * n * n))
        if m:
            # Intensity arrives in nuScenes units (0..255); the PFN sees it in 0..1 like the other channels.
            pts = torch.cat([pts[:, :3], pts[:, 3:4] / 255.0, pts[:, 4:]], dim=1)
            count = pts.new_zeros(m).index_add_(0, pillar_of_point, torch.ones_like(pts[:, 0]))
            mean_xyz = pts.new_zeros((m, 3)).index_add_(0, pillar_of_point, pts[:, :3]) / count[:, None]
            local = pillar_cells % (n * n)
            center_x = (local // n).float() * g.cell_m - g.range_m + g.cell_m / 2
            center_y = (local % n).float() * g.cell_m - g.range_m + g.cell_m / 2
            centers = torch.stack([center_x, center_y], dim=1)
            decorated = torch.cat([pts, pts[:, :3] - mean_xyz[pillar_of_point],
                                   pts[:, :2] - centers[pillar_of_point]], dim=1)
            pfn = self.engines.get("pfn", self.pfn)
            feats = pfn(decorated).to(pts.dtype)
            index = pillar_of_point[:, None].expand(-1, c)
            if self.cfg.pillar_pool == "max":
                pooled = feats.new_zeros((m, c)).scatter_reduce(0, index, feats, reduce="amax", include_self=False)
            else:
                pooled = feats.new_zeros((m, c)).scatter_reduce(0, index, feats, reduce="mean", include_self=False)
            dense.index_copy_(1, pillar_cells, pooled.t())
        return dense.view(c, batch, n, n).transpose(0, 1).contiguous()


class LidarBevEncoder(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.block = BasicBlock(channels, channels)

    def forward(self, x):
        return self.block(x)


# -------------------------------------------------------------------------------------------- fusion and head
class ConvFuser(nn.Module):
    """Concatenate the BEV maps of the branches present and mix them with one 3x3 conv."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = conv_bn(in_channels, out_channels)

    def forward(self, maps: Sequence[torch.Tensor]):
        return self.conv(torch.cat(list(maps), dim=1))


class BevBackbone(nn.Module):
    """SECOND-FPN-lite: a full-resolution stage and a half-resolution stage, upsampled and concatenated."""

    def __init__(self, c: int):
        super().__init__()
        self.stage1 = nn.Sequential(conv_bn(c, c), conv_bn(c, c))
        self.stage2 = nn.Sequential(conv_bn(c, 2 * c, 3, 2), conv_bn(2 * c, 2 * c), conv_bn(2 * c, 2 * c))
        self.up = nn.Sequential(nn.ConvTranspose2d(2 * c, c, 2, 2, bias=False), nn.BatchNorm2d(c), nn.ReLU(True))
        self.out_channels = 2 * c

    def forward(self, x):
        x1 = self.stage1(x)
        return torch.cat([x1, self.up(self.stage2(x1))], dim=1)


class CenterHead(nn.Module):
    """CenterPoint-style dense head: per-class heatmap logits; offset, z, log size, (sin, cos) yaw, velocity."""

    def __init__(self, c_in: int, c_mid: int = 64):
        super().__init__()
        self.shared = conv_bn(c_in, c_mid)
        self.heatmap_branch = nn.Sequential(conv_bn(c_mid, c_mid), nn.Conv2d(c_mid, HEAD_CHANNELS["heatmap"], 1))
        self.regression_body = conv_bn(c_mid, c_mid)
        self.regression = nn.ModuleDict({k: nn.Conv2d(c_mid, ch, 1) for k, ch in HEAD_CHANNELS.items()
                                         if k != "heatmap"})
        # Focal-loss prior: start every cell at p = 0.1 so the first steps are not swamped by the background.
        nn.init.constant_(self.heatmap_branch[-1].bias, -2.19)

    def forward(self, x) -> dict:
        x = self.shared(x)
        out = {"heatmap": self.heatmap_branch(x)}
        r = self.regression_body(x)
        out.update({k: conv(r) for k, conv in self.regression.items()})
        return out


# ----------------------------------------------------------------------------------------------- the detector
class BEVFusion(nn.Module):
    """The fusion detector (cfg.use_camera) or the LiDAR-only detector (same LiDAR branch, same head).

    batch: {"points": [(P_b, 5) ego-frame tensors], and with the camera: "images" (B, N, 3, H, W) uint8 RGB
    or float in 0..1, "cam_to_ego" (B, N, 4, 4), "intrinsic" (B, N, 3, 3), "image_transform" (B, N, 3, 3),
    optionally "camera_keep" (B,): 0 zeroes that sample's camera BEV (camera dropout, the LiDAR-only decode)}.
    forward(batch, crop_plan=None) -> {"heatmap", "offset", "z", "size", "rot", "vel": (B, c, nx, ny),
    "depth_logits": (B, N, D, h, w) or None, "camera_mask": (B, N, h, w) or None}."""

    def __init__(self, cfg: NetworkConfig = NetworkConfig()):
        super().__init__()
        self.cfg = cfg
        self.pillars = PillarEncoder(cfg)
        self.lidar_bev = LidarBevEncoder(cfg.lidar_channels)
        fused_in = cfg.lidar_channels
        if cfg.use_camera:
            self.camera_backbone = CameraBackbone()
            self.camera_neck = CameraNeck(cfg.camera_channels, cfg.feature_stride)
            self.depth_net = DepthNet(cfg.camera_channels, cfg.depth_bins, cfg.camera_bev_channels)
            self.view_transform = LiftSplat(cfg)
            fused_in += cfg.camera_bev_channels
        self.fuser = ConvFuser(fused_in, cfg.bev_channels)
        self.bev_backbone = BevBackbone(cfg.bev_channels)
        self.head = CenterHead(self.bev_backbone.out_channels)
        # The dense subgraphs by name (model.backends.SUBGRAPHS: "camera", "pfn", "lidar_bev", "bev", "head"); an
        # entry here (an ONNX Runtime / TensorRT session, model.backends.attach) runs instead of the PyTorch module.
        # Empty: eager PyTorch. Scatter, pooling and the lift-splat geometry stay in PyTorch either way.
        self.engines: dict = {}
        self.pillars.engines = self.engines

    # -- camera stages
    @staticmethod
    def normalize_images(images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images
        return x - 0.5

    def camera_net(self, x: torch.Tensor) -> torch.Tensor:
        """The "camera" subgraph: normalized (M, 3, H, W) -> (M, D + C, H/s, W/s): backbone, neck, depth net."""
        return self.depth_net(self.camera_neck(*self.camera_backbone(x)))

    def camera_features(self, images_flat: torch.Tensor) -> torch.Tensor:
        """(M, 3, H, W) uint8 or 0..1 -> (M, D + C, H/s, W/s)."""
        x = self.normalize_images(images_flat)
        engine = self.engines.get("camera")
        return self.camera_net(x) if engine is None else engine(x)

    def lidar_block(self, x: torch.Tensor) -> torch.Tensor:
        """The "lidar_bev" subgraph: the pillar map (B, C, nx, ny) -> the LiDAR BEV features, same shape."""
        return self.engines.get("lidar_bev", self.lidar_bev)(x)

    def bev_net(self, x: torch.Tensor) -> torch.Tensor:
        """The "bev" subgraph: the concatenated branch maps (B, C_cam + C_lidar, X, Y) -> BEV backbone features."""
        return self.bev_backbone(self.fuser.conv(x))

    def bev_features(self, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """Fuser + BEV backbone on the branch maps (camera first when present), any window of the grid."""
        x = torch.cat(list(maps), dim=1)
        engine = self.engines.get("bev")
        return self.bev_net(x) if engine is None else engine(x)

    def head_outputs(self, x: torch.Tensor) -> dict:
        """The "head" subgraph: BEV backbone features -> the head's maps (fp32 whatever the precision ran)."""
        out = self.engines.get("head", self.head)(x)
        return {k: v.float() for k, v in out.items()}

    def camera_dense(self, images: torch.Tensor) -> tuple[torch.Tensor, None]:
        b, n = images.shape[:2]
        feats = self.camera_features(images.flatten(0, 1))
        return feats.view(b, n, *feats.shape[1:]), None

    def camera_sparse(self, images: torch.Tensor, plan) -> tuple[torch.Tensor, torch.Tensor]:
        """The sparse path: crop every camera's window (one shared shape), downsample if the plan says so, one
        batched backbone pass, upsample back to the feature stride, paste onto the full-image canvas.
        Returns the canvas (B, N, D + C, h, w) and the mask (B, N, h, w) of cells that hold real features."""
        from mmbev.model.sparse import crop_batch, paste_features  # sparse.py imports this module's config only

        b, n = images.shape[:2]
        crops = crop_batch(images, plan)  # (B*N, 3, hc, wc)
        if plan.downsample > 1:
            crops = F.avg_pool2d(crops.float(), plan.downsample)
        feats = self.camera_features(crops)
        if plan.downsample > 1:
            feats = F.interpolate(feats, scale_factor=plan.downsample, mode="bilinear", align_corners=False)
        h, w = self.cfg.feature_hw
        canvas, mask = paste_features(feats.view(b, n, *feats.shape[1:]), plan, (h, w), self.cfg.feature_stride)
        return canvas, mask

    # -- the whole model
    def forward(self, batch: dict, crop_plan=None) -> dict:
        points = batch["points"]
        lidar = self.lidar_block(self.pillars(points))
        maps = [lidar]
        depth_logits = camera_mask = None
        if self.cfg.use_camera:
            images = batch["images"]
            if tuple(images.shape[-2:]) != (self.cfg.image_height, self.cfg.image_width):
                raise ValueError(f"images must be {self.cfg.image_height}x{self.cfg.image_width}, "
                                 f"got {tuple(images.shape[-2:])}")
            if crop_plan is None:
                feats, camera_mask = self.camera_dense(images)
            else:
                feats, camera_mask = self.camera_sparse(images, crop_plan)
            camera, depth_logits = self.view_transform(feats, batch["cam_to_ego"].float(), batch["intrinsic"].float(),
                                                       batch["image_transform"].float(), camera_mask)
            keep = batch.get("camera_keep")
            if keep is not None:
                # Camera dropout (training): a sample whose camera BEV is zeroed teaches the fuser the LiDAR-only
                # decode the fusion head falls back to when camera features are late or absent.
                camera = camera * keep.to(camera.dtype).view(-1, 1, 1, 1)
            maps.insert(0, camera)
        out = self.head_outputs(self.bev_features(maps))
        out["depth_logits"] = depth_logits
        out["camera_mask"] = camera_mask
        return out
