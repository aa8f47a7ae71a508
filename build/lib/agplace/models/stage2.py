"""Stage 2 of AGPlace: modal-wise fusion (paper section 3.4, eqs. 9-11).

e_fuse is carried back into each modal space by a chart psi (a Linear to that modality's width),
broadcast-added to the last-level map, decoded by one residual block (torchvision's BasicBlock for the
image, agplace.sparse's ECABasicBlock for the voxels) and GeM-pooled into e'_2D and e'_3D.
"""

from __future__ import annotations

from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock as ImageBasicBlock

from agplace.models.pooling import GeM2d, projection
from agplace.sparse import ECABasicBlock, GeM, SparseTensor, broadcast_add


class Stage2(nn.Module):
    """Decodes the last-level 2D and 3D maps, with e_fuse injected, into the modal embeddings.

    Args:
        channels_2d: width of the last image map (the image backbone's ``out_channels``, 256).
        channels_3d: width of the last voxel map (the voxel backbone's ``out_channels``, 256).
        fusion_dim: width of e_fuse (256); ``None`` builds no charts psi and decodes the maps without
            injection (the "w/o stage 1" ablation, where there is no e_fuse).
        out_dim: width of e'_2D and e'_3D; a Linear follows the GeM where a map's width differs.
        gem_p: initial GeM exponent of both poolings (learnable).
        bn_momentum: BatchNorm momentum of the sparse decoder block.

    Attributes:
        out_dim: width of the two embeddings.
    """

    def __init__(
        self,
        channels_2d: int = 256,
        channels_3d: int = 256,
        fusion_dim: int | None = 256,
        out_dim: int = 256,
        gem_p: float = 3.0,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__()
        self.channels_2d, self.channels_3d = int(channels_2d), int(channels_3d)
        self.fusion_dim = int(fusion_dim) if fusion_dim is not None else None
        self.out_dim = int(out_dim)
        self.psi_2d: nn.Module | None = None
        self.psi_3d: nn.Module | None = None
        if self.fusion_dim is not None:  # eq. 9: charts from the fusion manifold to each modal space
            self.psi_2d = nn.Linear(self.fusion_dim, self.channels_2d)
            self.psi_3d = nn.Linear(self.fusion_dim, self.channels_3d)
        self.decoder_2d = ImageBasicBlock(self.channels_2d, self.channels_2d)
        self.decoder_3d = ECABasicBlock(self.channels_3d, self.channels_3d, bn_momentum=bn_momentum)
        self.pool_2d = GeM2d(self.channels_2d, self.out_dim, p=gem_p)
        self.pool_3d = GeM(p=gem_p)
        self.proj_3d = projection(self.channels_3d, self.out_dim)

    @property
    def injects(self) -> bool:
        """Whether this stage expects an e_fuse to inject (it has charts psi)."""
        return self.fusion_dim is not None

    def _check(self, map_2d: Tensor, map_3d: SparseTensor, e_fuse: Tensor | None) -> None:
        if map_2d.ndim != 4 or map_2d.shape[1] != self.channels_2d:
            raise ValueError(f"map_2d must be [B, {self.channels_2d}, H, W], got {tuple(map_2d.shape)}")
        batch = map_2d.shape[0]
        if map_3d.num_channels != self.channels_3d or map_3d.batch_size != batch:
            raise ValueError(
                f"map_3d must have {self.channels_3d} channels and batch size {batch}, "
                f"got {map_3d.num_channels} and {map_3d.batch_size}"
            )
        if self.injects and e_fuse is None:
            raise ValueError("this Stage2 has charts psi (fusion_dim is set) and needs e_fuse")
        if not self.injects and e_fuse is not None:
            raise ValueError("this Stage2 was built with fusion_dim=None and cannot inject e_fuse")
        if e_fuse is not None and tuple(e_fuse.shape) != (batch, self.fusion_dim):
            raise ValueError(f"e_fuse must be [{batch}, {self.fusion_dim}], got {tuple(e_fuse.shape)}")

    def forward(
        self, map_2d: Tensor, map_3d: SparseTensor, e_fuse: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """map_2d [B, C2, H, W], map_3d (C3 channels, B items), e_fuse [B, fusion_dim] or None
        -> (e'_2D [B, out_dim], e'_3D [B, out_dim]).

        An item without voxels pools to zeros on the 3D side (then projected where widths differ)."""
        self._check(map_2d, map_3d, e_fuse)
        if e_fuse is not None:  # eqs. 10-11: broadcast addition onto the last-level maps
            map_2d = map_2d + self.psi_2d(e_fuse)[:, :, None, None]
            map_3d = broadcast_add(map_3d, self.psi_3d(e_fuse))
        e_2d = self.pool_2d(self.decoder_2d(map_2d))
        e_3d = self.proj_3d(self.pool_3d(self.decoder_3d(map_3d)))
        return e_2d, e_3d
