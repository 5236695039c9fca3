"""The 2D3D-MATR point backbone: a KPConv-FPN.

Block table at ``num_stages = 4`` (c = ``init_channels``, r0 = ``init_radius``, s0 = ``init_sigma``; stage i uses
radius r0 * 2^i and sigma s0 * 2^i):

| block                     | q / s points, table     | channels           | r, sigma   |
|---------------------------|-------------------------|--------------------|------------|
| encoder1_1 KPConvBlock    | P0 / P0, neighbors[0]   | in -> c            | r0, s0     |
| encoder1_2 KPResidual     | P0 / P0, neighbors[0]   | c -> 2c            | r0, s0     |
| encoder2_1 strided        | P1 / P0, subsampling[0] | 2c -> 2c           | r0, s0     |
| encoder2_2, encoder2_3    | P1 / P1, neighbors[1]   | 2c -> 4c -> 4c     | 2r0, 2s0   |
| encoder3_1 strided        | P2 / P1, subsampling[1] | 4c -> 4c           | 2r0, 2s0   |
| encoder3_2, encoder3_3    | P2, neighbors[2]        | 4c -> 8c -> 8c     | 4r0, 4s0   |
| encoder4_1 strided        | P3 / P2, subsampling[2] | 8c -> 8c           | 4r0, 4s0   |
| encoder4_2, encoder4_3    | P3, neighbors[3]        | 8c -> 16c -> 16c   | 8r0, 8s0   |
| decoder3                  | interp(P2 <- P3) ++ f3  | 24c -> 8c          |            |
| decoder2                  | interp(P1 <- P2) ++ f2  | 12c -> 4c          |            |
| decoder1 + out_proj       | interp(P0 <- P1) ++ f1  | 6c -> 2c -> out    |            |

Other ``num_stages`` follow the same pattern (each extra stage: strided block, then two blocks doubling width).
"""

from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from fsi2p.models.kpconv import KPConvBlock, KPResidualBlock, UnaryBlockPackMode, knn_interpolate


class PointBackbone(nn.Module):
    """KPConv-FPN. forward(feats, points, neighbors, subsampling, upsampling) ->
    ``[f_fine (N0, out_channels), (N1, 4c), ..., f_coarse (N_{S-1}, 2^S c)]`` for S = ``num_stages``
    (paper size: (N0, 128), (N1, 256), (N2, 512), (N3, 1024)). The last entry is the raw deepest-encoder output
    (not decoded), as in the baseline.

    Inputs (as in :class:`fsi2p.records.Batch`): feats (N0, in_channels); points: S tensors (N_i, 3); neighbors: S
    tensors (N_i, k_i) padded with N_i; subsampling: S-1 tensors (N_{i+1}, k_i) into stage i, padded with N_i;
    upsampling: S-1 tensors (N_i, k_{i+1}) into stage i+1, padded with N_{i+1}.
    """

    def __init__(self, in_channels: int = 1, init_channels: int = 64, out_channels: int = 128, kernel_size: int = 15,
                 init_radius: float = 0.0625, init_sigma: float = 0.05, num_stages: int = 4):
        super().__init__()
        if num_stages < 2:
            raise ValueError(f"PointBackbone needs at least 2 stages, got {num_stages}")
        self.num_stages = num_stages
        self.in_channels = in_channels
        self.init_channels = init_channels
        self.out_channels = out_channels
        c, r, s, k = init_channels, init_radius, init_sigma, kernel_size

        self.encoder1_1 = KPConvBlock(in_channels, c, k, r, s)
        self.encoder1_2 = KPResidualBlock(c, 2 * c, k, r, s)
        for i in range(1, num_stages):
            w = c * 2 ** i  # width entering stage i
            r_prev, s_prev, r_i, s_i = r * 2 ** (i - 1), s * 2 ** (i - 1), r * 2 ** i, s * 2 ** i
            setattr(self, f"encoder{i + 1}_1", KPResidualBlock(w, w, k, r_prev, s_prev, strided=True))
            setattr(self, f"encoder{i + 1}_2", KPResidualBlock(w, 2 * w, k, r_i, s_i))
            setattr(self, f"encoder{i + 1}_3", KPResidualBlock(2 * w, 2 * w, k, r_i, s_i))
        for i in range(num_stages - 2, -1, -1):
            w = c * 2 ** (i + 1)  # encoder width of stage i
            setattr(self, f"decoder{i + 1}", UnaryBlockPackMode(2 * w + w, w))
        self.out_proj = nn.Linear(2 * c, out_channels)

    def _encoder(self, stage: int, block: int) -> nn.Module:
        return getattr(self, f"encoder{stage + 1}_{block}")

    def forward(self, feats: Tensor, points: list[Tensor], neighbors: list[Tensor], subsampling: list[Tensor],
                upsampling: list[Tensor]) -> list[Tensor]:
        n = self.num_stages
        if len(points) < n or len(neighbors) < n or len(subsampling) < n - 1 or len(upsampling) < n - 1:
            raise ValueError(f"PointBackbone needs a {n}-stage pyramid, got {len(points)} point stages, "
                             f"{len(neighbors)} neighbour, {len(subsampling)} subsampling and {len(upsampling)} "
                             f"upsampling tables")
        if feats.shape != (points[0].shape[0], self.in_channels):
            raise ValueError(f"feats must be ({points[0].shape[0]}, {self.in_channels}), got {tuple(feats.shape)}")

        p0, nb0 = points[0], neighbors[0]
        x = self.encoder1_2(p0, p0, self.encoder1_1(p0, p0, feats, nb0), nb0)
        skips = [x]
        for i in range(1, n):
            pi, nbi = points[i], neighbors[i]
            x = self._encoder(i, 1)(pi, points[i - 1], x, subsampling[i - 1])
            x = self._encoder(i, 2)(pi, pi, x, nbi)
            x = self._encoder(i, 3)(pi, pi, x, nbi)
            skips.append(x)

        outputs = [x]
        latent = x
        for i in range(n - 2, -1, -1):
            up = knn_interpolate(points[i], points[i + 1], latent, upsampling[i])
            latent = getattr(self, f"decoder{i + 1}")(torch.cat([up, skips[i]], dim=1))
            outputs.append(latent)
        outputs[-1] = self.out_proj(outputs[-1])
        outputs.reverse()
        return outputs
