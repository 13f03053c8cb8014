"""What every kernel module shares: the named records passed between kernels (packed
body, settings, frame data, workspace, outputs) and the column names of the
per-component statistics and the frame summary. No numba import: the Python side
builds these records without compiling anything.

The records are :class:`typing.NamedTuple` classes: numba passes them as typed tuples
(a field read is a constant-index load), and they keep the kernels' argument lists short
and named instead of 30–40 positional arguments.

Reference counts: numba counts a reference to every array of a tuple each time a
function binds it (argument or local variable), and its pruning pass drops that pair
only when the tuple dies in the block it was bound in, before any call or loop. So a
kernel that takes a record reads the fields it needs into locals at its top and then
never touches the record again; a record kept alive across a loop or a call costs an
atomic increment and decrement per array member and call (≈ 15 ns each: ≈ 0.5 µs for
the :class:`Workspace`), a field read once at the top only what the array itself costs.
The loops build the small records the helpers share (:class:`Component`,
:class:`Residuals`) once, at their top.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class KernelBody(NamedTuple):
    """A body flattened for the kernels (see :class:`solver.production.PackedBody`).

    Components (agents linked by the chain or a shared clock group) are solved
    independently: ``comp_agents[comp_ptr[c]:comp_ptr[c+1]]`` are component c's agents,
    parents first, ``comp_groups[comp_gptr[c]:comp_gptr[c+1]]`` its clock groups;
    ``loc[a]`` is a's index inside its component; ``anc_idx[anc_ptr[a]:anc_ptr[a+1]]`` is
    a's chain, root first, a included.
    """

    anchors: np.ndarray  # (n_anchors, 3) m
    lengths: np.ndarray  # (n_agents,) m
    base: np.ndarray  # (n_agents, 3) m, base point of each root limb
    parent: np.ndarray  # (n_agents,) int64, -1 for a root
    group: np.ndarray  # (n_agents,) int64 clock group, -1 for the anchors' clock
    comp_ptr: np.ndarray
    comp_agents: np.ndarray
    comp_gptr: np.ndarray
    comp_groups: np.ndarray
    loc: np.ndarray
    anc_ptr: np.ndarray
    anc_idx: np.ndarray


class Component(NamedTuple):
    """One component's view of the packed body, as the model kernels read it: its agents
    and clock groups as slices (views) of ``comp_agents``/``comp_groups``, the body-wide
    arrays as they are (built by :func:`solver.kernels.geometry.component_of`)."""

    agents: np.ndarray  # (na_c,) int64, its agents, parents first
    groups: np.ndarray  # (ng_c,) int64, its clock groups
    group: np.ndarray  # (n_agents,) int64 clock group of every agent, -1 for the anchors'
    anchors: np.ndarray  # (n_anchors, 3) m
    parent: np.ndarray  # (n_agents,) int64, -1 for a root
    lengths: np.ndarray  # (n_agents,) m
    base: np.ndarray  # (n_agents, 3) m, base point of each root limb
    loc: np.ndarray  # (n_agents,) int64 local index: agent a's parameters are 2·loc, 2·loc+1
    anc_ptr: np.ndarray  # a's chain is anc_idx[anc_ptr[a]:anc_ptr[a+1]], root first
    anc_idx: np.ndarray


class Residuals(NamedTuple):
    """The residuals of one state, the weights they are taken with and the per-clock-group
    sums that eliminate the offsets: :class:`Workspace`'s current or trial state (which
    share the weights array), or the trial arrays with the base weights."""

    r: np.ndarray  # (na, nr) d̂ − d, m (0 where w = 0)
    w: np.ndarray  # (na, nr) weights, m⁻²
    Sw: np.ndarray  # (ng,) Σ w per clock group
    Swr: np.ndarray  # (ng,) Σ w r per clock group


class Settings(NamedTuple):
    """The solver options the kernels read (fixed per :class:`ProductionSolver`)."""

    dirs: np.ndarray  # (n, 3) Fibonacci grid of the global initialiser
    chi2_thr: np.ndarray  # chi2_thr[dof]: lost-track threshold on objective/dof
    tol: np.ndarray  # [step tolerance (rad), decrement tolerance (χ²), Newton 1/0]
    robust: int  # ROBUST_NONE or ROBUST_HUBER
    huber_k: float  # Huber threshold, standard deviations
    rank_rtol: float  # relative pivot / eigenvalue threshold of the observability test
    beam: int  # partial solutions kept per level of the initialiser
    n_seeds: int  # complete candidates refined by LM
    nms_cos: float  # cosine below which two grid candidates are distinct
    init_iter: int  # LM iterations per refined candidate
    reinit: bool  # run the lost-track test on warm starts
    want_cov: bool  # compute the position covariance


class FrameData(NamedTuple):
    """One frame's measurements as the kernels take them."""

    ranges: np.ndarray  # (na, nr) pseudo-ranges, m, NaN/inf missing
    sigma: np.ndarray  # (na, nr) σ per range, m
    quality: np.ndarray  # (na, nr) uint8 quality bytes (read only with use_quality)
    use_quality: bool  # quality 0 = missing; σ inflated by (255/q)^quality_power
    quality_power: float


class Workspace(NamedTuple):
    """Scratch arrays of one solve (allocated once per call, or once per batch chunk).

    ``Ut``, ``At`` and ``trial`` are the trial state of an LM step; ``A`` and ``cur``
    (with the caller's directions U) the current state.
    """

    A: np.ndarray  # (na, 3) agent positions, m
    cur: Residuals  # (na, nr) residuals d̂ − d, effective (Huber-reweighted) weights, sums
    E: np.ndarray  # (na, 2, 3) tangent bases
    H: np.ndarray  # (m, m) projected normal matrix Jᵀ W P J
    g: np.ndarray  # (m,) projected gradient Jᵀ W P r
    S: np.ndarray  # (ng, m) per-group Σ w J rows (the projection)
    Hd: np.ndarray  # (m, m) damped matrix / its Cholesky factor
    dlt: np.ndarray  # (m,) step
    Ut: np.ndarray
    At: np.ndarray
    trial: Residuals  # the trial state's, with the same weights array as cur
    jr: np.ndarray  # (2·depth,) one Jacobian row's non-zeros
    jc: np.ndarray  # (2·depth,) int64, their columns
    Ubest: np.ndarray  # (na, 3) best refined candidate of the initialiser
    w_base: np.ndarray  # (na, nr) measurement weights 1/σ² (0: unusable)
    Sn: np.ndarray  # (m, m) second-order (residual curvature) term
    C: np.ndarray  # (m, m) angle covariance (finalisation)
    null_diag: np.ndarray  # (m,) diagonal of the null-space projector
    Linv: np.ndarray  # (m, m) inverse Cholesky factor
    lam_state: np.ndarray  # (nc, 2) LM (λ, ν) per component, kept between chunks
    active: np.ndarray  # (nc,) bool, components still iterating
    no_trace: np.ndarray  # empty: LM records no cost trace
    kv: np.ndarray  # (64, 3) chain tangent vectors (a chain has ≤ 32 agents)
    kc: np.ndarray  # (64,) int64, their columns
    kn: np.ndarray  # (64,) their projections
    acc: np.ndarray  # (m,) geodesic acceleration
    Swc: np.ndarray  # (ng,) its per-group Σ w·c
    acc_rhs: np.ndarray  # (m,) its right-hand side Jᵀ W P c


class Outputs(NamedTuple):
    """Where one frame's results go (see :class:`solver.api.SolveResult`)."""

    az: np.ndarray  # (na,) rad
    po: np.ndarray  # (na,) rad
    pos: np.ndarray  # (na, 3) m
    cov: np.ndarray  # (na, 3, 3) m²
    valid: np.ndarray  # (na,) bool
    off: np.ndarray  # (max(ng, 1),) m, NaN without data
    cstats: np.ndarray  # (nc, N_CS), columns CS_*
    summary: np.ndarray  # (N_SUMMARY,), columns SM_*


class BatchOutputs(NamedTuple):
    """Per-frame results of a batch, frame index first (no covariance)."""

    az: np.ndarray  # (nf, na)
    po: np.ndarray  # (nf, na)
    pos: np.ndarray  # (nf, na, 3)
    off: np.ndarray  # (nf, max(ng, 1))
    valid: np.ndarray  # (nf, na)
    summary: np.ndarray  # (nf, N_SUMMARY)


# Robust modes.
ROBUST_NONE = 0
ROBUST_HUBER = 1

# Columns of the per-component statistics array.
CS_ITERS = 0
CS_CONVERGED = 1
CS_COST = 2  # weighted cost rᵀWPr at the solution (dimensionless, σ-normalised)
CS_DOF = 3  # degrees of freedom: used ranges − rank − offsets with data
CS_SUMW = 4  # Σ w over used ranges (m⁻²)
CS_STATUS = 5
CS_NUSED = 6
CS_RANK = 7
CS_OBJECTIVE = 8  # the objective being minimised (Huber loss with robust="huber")
N_CS = 9

# Columns of the frame summary.
SM_ITERS = 0  # iterations, max over components
SM_CONVERGED = 1  # 1.0 when every component converged and every agent is valid
SM_COST = 2  # Σ CS_COST
SM_DOF = 3  # Σ CS_DOF
SM_SUMW = 4  # Σ CS_SUMW
SM_STATUS = 5  # frame status code (solver.kernels.status)
SM_NVALID = 6  # valid agents
N_SUMMARY = 7
