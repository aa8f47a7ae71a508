"""Stage 1 of AGPlace: the fusion manifold (paper section 3.3, eqs. 4-8).

At each backbone level l the pooled 2D and 3D vectors are mapped by charts into the C-dimensional fusion
space; their sum is the momentum m^l. The state starts at m^l (first level processed) or at m^l plus the
previous level's end state, and is then moved by a state update: a neural ODE by default, or the MLP and
attention updates of the paper's Table 5 ablation. The end state of the last level processed is e_fuse.

A state update is any module with ``forward(state [B, C], charts [B, 2, C]) -> [B, C]``; ``charts`` holds
the level's chart vectors (phi_2D f_2D, phi_3D f_3D), which only the attention update reads. Which
update and which solver is a choice of class and constructor arguments, made in the config.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn
from torchdiffeq import odeint, odeint_adjoint

from agplace.models.pooling import projection
from agplace.precision import at_least_float32
from agplace.sparse import SparseTensor, global_avg_pool, grid_avg_pool

FIXED_STEP_METHODS = ("euler", "midpoint", "heun2", "heun3", "rk4", "explicit_adams", "implicit_adams")
"""torchdiffeq solvers on a fixed grid: they take ``step_size``."""
ADAPTIVE_METHODS = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")
"""torchdiffeq solvers with adaptive steps: they take ``rtol`` and ``atol``."""

DIRECTIONS = ("last_to_first", "first_to_last")
"""Fusion directions: the paper's L -> 1 (default, Table 5's best) and the 1 -> L ablation."""


class StateUpdate(nn.Module, abc.ABC):
    """Moves a fusion state from its initial value gamma(0) to its end value gamma(T) at one level."""

    @abc.abstractmethod
    def forward(self, state: Tensor, charts: Tensor) -> Tensor:
        """state: gamma(0) [B, C]; charts: [B, 2, C] (phi_2D f_2D, phi_3D f_3D) -> gamma(T) [B, C]."""


class ReLULinearField(nn.Module):
    """The official vector field, ``d gamma / dt = ReLU(Linear(gamma))``: autonomous, Lipschitz in gamma.

    Args:
        dim: state width C.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, dim)

    def forward(self, t: Tensor, state: Tensor) -> Tensor:
        """t: scalar time (unused); state [B, C] -> d state / dt [B, C]."""
        return torch.relu(self.linear(state))


class ODEUpdate(StateUpdate):
    """gamma(T) = gamma(0) + integral_0^T f(gamma(t)) dt, solved by torchdiffeq (eq. 8).

    Distinct initial states give distinct end states (the paper's Theorem 1), which is why the paper
    prefers it to the MLP and attention updates.

    Args:
        dim: state width C.
        method: torchdiffeq solver, one of :data:`FIXED_STEP_METHODS` or :data:`ADAPTIVE_METHODS`
            (official: ``"euler"``).
        step_size: step of the fixed-grid solvers (official: 0.1, so ten Euler steps over [0, 1]).
        t_end: end time T (official: 1.0).
        adjoint: back-propagate with the adjoint method (memory O(1) in the steps, one extra solve).
        rtol, atol: tolerances of the adaptive solvers (official: 1e-3 both).
        field: factory of the vector field, called as ``field(dim)``; a module ``forward(t, state)``.
    """

    def __init__(
        self,
        dim: int,
        method: str = "euler",
        step_size: float = 0.1,
        t_end: float = 1.0,
        adjoint: bool = False,
        rtol: float = 1e-3,
        atol: float = 1e-3,
        field: Callable[[int], nn.Module] = ReLULinearField,
    ) -> None:
        super().__init__()
        if method not in FIXED_STEP_METHODS + ADAPTIVE_METHODS:
            raise ValueError(
                f"unknown ODE method {method!r}; choose from {FIXED_STEP_METHODS + ADAPTIVE_METHODS}"
            )
        if not t_end > 0:
            raise ValueError(f"t_end must be positive, got {t_end}")
        if method in FIXED_STEP_METHODS and not 0 < step_size <= t_end:
            raise ValueError(f"step_size must be in (0, t_end={t_end}], got {step_size}")
        self.method = method
        self.step_size = float(step_size)
        self.t_end = float(t_end)
        self.adjoint = adjoint
        self.rtol, self.atol = float(rtol), float(atol)
        self.field = field(dim)
        fixed = method in FIXED_STEP_METHODS
        self._solver_kwargs = {
            "rtol": self.rtol,
            "atol": self.atol,
            "method": method,
            "options": {"step_size": self.step_size} if fixed else None,
        }

    def forward(self, state: Tensor, charts: Tensor | None = None) -> Tensor:
        """state [B, C] -> end state [B, C]; ``charts`` is not used (the dynamics are autonomous).

        The state is integrated in float32 at least (under mixed precision the field's Linear still runs in
        the autocast dtype, but the sum of the steps is not rounded to it; a half-precision grid or state
        would drift), and the end state is returned in float32 at least."""
        state = at_least_float32(state)  # the identity in a float32 run
        t = torch.tensor([0.0, self.t_end], dtype=state.dtype, device=state.device)
        kwargs = self._solver_kwargs
        if self.adjoint:
            path = odeint_adjoint(
                self.field, state, t, adjoint_params=tuple(self.field.parameters()), **kwargs
            )
        else:
            path = odeint(self.field, state, t, **kwargs)
        return path[-1]

    def extra_repr(self) -> str:
        step = f"step_size={self.step_size}" if self.method in FIXED_STEP_METHODS else (
            f"rtol={self.rtol}, atol={self.atol}"
        )
        return f"method={self.method!r}, {step}, t_end={self.t_end}, adjoint={self.adjoint}"


class MLPUpdate(StateUpdate):
    """gamma(T) = MLP(gamma(0)), a direct map (Linear, ReLU, Linear): Table 5's "w/ MLP".

    Args:
        dim: state width C.
        hidden_dim: hidden width (default C).
    """

    def __init__(self, dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        hidden_dim = int(hidden_dim or dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, dim))

    def forward(self, state: Tensor, charts: Tensor | None = None) -> Tensor:
        """state [B, C] -> [B, C]; ``charts`` is not used."""
        return self.mlp(state)


class AttentionUpdate(StateUpdate):
    """gamma(T) = gamma(0) + MHA(query = gamma(0), keys = values = [gamma(0), phi_2D f_2D, phi_3D f_3D]).

    Table 5's "w/ attention": the state attends over itself and the level's two chart tokens
    (pre-LayerNorm on the tokens, residual on the state).

    Args:
        dim: state width C (divisible by ``heads``).
        heads: attention heads.
        dropout: attention dropout.
    """

    def __init__(self, dim: int, heads: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"AttentionUpdate: dim {dim} is not divisible by heads {heads}")
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(self, state: Tensor, charts: Tensor) -> Tensor:
        """state [B, C], charts [B, 2, C] -> [B, C]."""
        if charts.ndim != 3 or charts.shape[0] != state.shape[0] or charts.shape[2] != state.shape[1]:
            raise ValueError(
                f"charts must be [B={state.shape[0]}, K, C={state.shape[1]}], got {tuple(charts.shape)}"
            )
        tokens = self.norm(torch.cat([state[:, None], charts], dim=1))  # [B, 1 + K, C]
        out, _ = self.attn(tokens[:, :1], tokens, tokens, need_weights=False)
        return state + out[:, 0]


def level_order(num_levels: int, direction: str) -> tuple[int, ...]:
    """Backbone level indices (0 = finest) in processing order for a fusion direction."""
    if direction not in DIRECTIONS:
        raise ValueError(f"unknown fusion direction {direction!r}; choose from {DIRECTIONS}")
    order = tuple(range(num_levels))
    return order[::-1] if direction == "last_to_first" else order


class FusionManifold(nn.Module):
    """Builds the fusion embedding e_fuse [B, dim] from the multi-level 2D and 3D maps.

    Args:
        channels_2d: width of each image level, finest first (the image backbone's ``level_channels``).
        channels_3d: width of each voxel level, finest first (the voxel backbone's ``level_channels``).
        dim: fusion width C (official: 256). The first three are the widths a :class:`GroundModel` passes
            when it builds its stage 1 (:data:`agplace.models.ground.FusionFactory`); a config leaves them out.
        update: state updates, either a factory called once per level as ``update(dim)`` (a class such
            as :class:`ODEUpdate`, or in YAML a ``class_path`` with ``init_args`` but no ``dim``), or
            one :class:`StateUpdate` module per level, indexed like the levels (finest first).
        direction: ``"last_to_first"`` (the paper, L -> 1) or ``"first_to_last"``; fixed into
            :attr:`order` at construction.
        grid: the 3D side's pooling: 1 (the paper's eq. 6, global average) or G > 1, the average over
            each cell of a G x G grid on the ground around the sensor (:func:`agplace.sparse.grid_avg_pool`),
            so the 3D chart sees where structures lie (its input is then C_l * G^2 wide). Meant for
            north-up clouds cropped to the tile's footprint, whose layout the aerial tile shares.
        grid_half_width: half the side of the gridded square, in metres (the tile footprint's half width).
        voxel_size: the voxel edge in metres (the module's ``voxel_size``), to place the grid.

    Attributes:
        order: level indices in processing order; e_fuse is the end state of ``order[-1]``.
        charts_2d, charts_3d: per-level charts phi (Linear to ``dim``; identity where the width is ``dim``).
        updates: per-level state updates, indexed like the levels.
    """

    def __init__(
        self,
        channels_2d: Sequence[int] = (64, 128, 256),
        channels_3d: Sequence[int] = (64, 128, 256),
        dim: int = 256,
        update: Callable[[int], StateUpdate] | Sequence[StateUpdate] = ODEUpdate,
        direction: str = "last_to_first",
        grid: int = 1,
        grid_half_width: float | None = None,
        voxel_size: float | None = None,
    ) -> None:
        super().__init__()
        self.grid = int(grid)
        if self.grid < 1:
            raise ValueError(f"grid must be >= 1, got {grid}")
        if self.grid > 1 and not (grid_half_width and grid_half_width > 0 and voxel_size and voxel_size > 0):
            raise ValueError(
                f"grid {self.grid} needs a positive grid_half_width (metres) and voxel_size, "
                f"got {grid_half_width} and {voxel_size}"
            )
        self.grid_half_width = float(grid_half_width) if grid_half_width else None
        self.voxel_size = float(voxel_size) if voxel_size else None
        self.channels_2d = tuple(int(c) for c in channels_2d)
        self.channels_3d = tuple(int(c) for c in channels_3d)
        if not self.channels_2d or len(self.channels_2d) != len(self.channels_3d):
            raise ValueError(
                f"channels_2d {self.channels_2d} and channels_3d {self.channels_3d} must be non-empty "
                "and have one width per level each"
            )
        self.dim = int(dim)
        self.direction = direction
        self.order = level_order(len(self.channels_2d), direction)
        self.charts_2d = nn.ModuleList(projection(c, self.dim) for c in self.channels_2d)
        self.charts_3d = nn.ModuleList(projection(c * self.grid**2, self.dim) for c in self.channels_3d)
        self.updates = nn.ModuleList(self._build_updates(update))

    def _build_updates(self, update: Callable[[int], StateUpdate] | Sequence[StateUpdate]) -> list[nn.Module]:
        levels = len(self.channels_2d)
        if isinstance(update, nn.Module) and not isinstance(update, nn.ModuleList):
            raise TypeError(
                "update must be a factory (e.g. the class ODEUpdate) or one module per level, "
                f"not a single {type(update).__name__} instance"
            )
        if isinstance(update, (Sequence, nn.ModuleList)):
            modules = list(update)
            if len(modules) != levels:
                raise ValueError(f"update has {len(modules)} modules for {levels} levels")
        else:
            modules = [update(self.dim) for _ in range(levels)]
        for i, m in enumerate(modules):
            if not isinstance(m, nn.Module):
                raise TypeError(f"update for level {i} is a {type(m).__name__}, not an nn.Module")
        return modules

    def _check(self, maps_2d: Sequence[Tensor], maps_3d: Sequence[SparseTensor]) -> int:
        levels = len(self.channels_2d)
        if len(maps_2d) != levels or len(maps_3d) != levels:
            raise ValueError(
                f"FusionManifold has {levels} levels, got {len(maps_2d)} maps_2d and {len(maps_3d)} maps_3d"
            )
        batch = maps_2d[0].shape[0]
        for i, (m2, m3) in enumerate(zip(maps_2d, maps_3d)):
            if m2.ndim != 4 or m2.shape[0] != batch or m2.shape[1] != self.channels_2d[i]:
                raise ValueError(
                    f"maps_2d[{i}] must be [B={batch}, {self.channels_2d[i]}, H, W], got {tuple(m2.shape)}"
                )
            if m3.batch_size != batch or m3.num_channels != self.channels_3d[i]:
                raise ValueError(
                    f"maps_3d[{i}] must have batch size {batch} and {self.channels_3d[i]} channels, "
                    f"got {m3.batch_size} and {m3.num_channels}"
                )
        return batch

    def forward(self, maps_2d: Sequence[Tensor], maps_3d: Sequence[SparseTensor]) -> Tensor:
        """maps_2d: [B, C_l, H_l, W_l] per level; maps_3d: SparseTensor per level; -> e_fuse [B, dim].

        An item without voxels pools to zeros on the 3D side (its momentum is then the 2D chart plus the
        3D chart's bias), so a dropped LiDAR still yields a defined embedding.
        """
        self._check(maps_2d, maps_3d)
        state: Tensor | None = None
        for level in self.order:
            f_2d = maps_2d[level].mean(dim=(2, 3))  # eq. 6, global average pooling
            f_3d = self._pool_3d(maps_3d[level])
            charts = torch.stack([self.charts_2d[level](f_2d), self.charts_3d[level](f_3d)], dim=1)
            momentum = charts.sum(dim=1)  # eq. 5
            start = momentum if state is None else momentum + state  # eq. 4
            state = self.updates[level](start, charts)  # eq. 8
        return state

    def _pool_3d(self, x: SparseTensor) -> Tensor:
        """[B, C] (global average) or [B, C * grid^2] (per ground cell)."""
        if self.grid == 1:
            return global_avg_pool(x)
        return grid_avg_pool(x, self.grid, self.grid_half_width / self.voxel_size)

    def extra_repr(self) -> str:
        grid = f", grid={self.grid}, grid_half_width={self.grid_half_width}" if self.grid > 1 else ""
        return f"dim={self.dim}, direction={self.direction!r}, order={self.order}{grid}"
