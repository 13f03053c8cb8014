"""Batch entry points: many frames in one compiled call (serial, tracking, or split
over numba's worker threads), each through :func:`solver.kernels.frame.solve_frame_ws`."""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from solver.kernels.common import N_CS, BatchOutputs, FrameData, KernelBody, Outputs, Settings
from solver.kernels.frame import solve_frame_ws
from solver.kernels.jit import kernel, parallel_kernel
from solver.kernels.workspace import workspace_for


@kernel
def solve_frames(pb: KernelBody, cfg: Settings, frames: FrameData, U0: np.ndarray,
                 cold: np.ndarray, tracking: bool, max_iter: int, f0: int, f1: int,
                 out: BatchOutputs) -> None:
    """Frames f0..f1−1 of ``frames.ranges`` (n_frames, n_agents, n_anchors) with one
    workspace.

    Frame f starts from ``U0[f]`` (or a global search where ``cold[f]``); with
    ``tracking`` every frame after f0 starts from the previous estimate.
    ``frames.sigma`` has one row per frame or a single row; ``frames.quality`` one per
    frame when ``use_quality``. No covariance (``cfg.want_cov`` is expected False).
    """
    nf = frames.ranges.shape[0]
    na = pb.lengths.shape[0]
    ws = workspace_for(pb)
    U = np.empty((na, 3))
    cov = np.zeros((na, 3, 3))
    cstats = np.zeros((pb.comp_ptr.shape[0] - 1, N_CS))
    for f in range(f0, f1):
        if not tracking or f == f0:
            for a in range(na):
                for x in range(3):
                    U[a, x] = U0[f, a, x]
            c0 = cold[f]
        else:
            c0 = False  # U holds the previous frame's estimate
        qf = frames.quality[f] if frames.use_quality else frames.quality[0]
        sf = frames.sigma[f] if frames.sigma.shape[0] == nf else frames.sigma[0]
        frame = FrameData(frames.ranges[f], sf, qf, frames.use_quality, frames.quality_power)
        frame_out = Outputs(out.az[f], out.po[f], out.pos[f], cov, out.valid[f], out.off[f],
                            cstats, out.summary[f])
        solve_frame_ws(pb, cfg, frame, U, c0, max_iter, math.inf, 1, ws, frame_out)


@kernel
def solve_batch_frames(pb: KernelBody, cfg: Settings, frames: FrameData, U0: np.ndarray,
                       cold: np.ndarray, tracking: bool, max_iter: int,
                       out: BatchOutputs) -> None:
    """Every frame in sequence (see :func:`solve_frames`)."""
    solve_frames(pb, cfg, frames, U0, cold, tracking, max_iter, 0, frames.ranges.shape[0],
                 out)


@parallel_kernel
def solve_batch_frames_parallel(pb: KernelBody, cfg: Settings, frames: FrameData,
                                U0: np.ndarray, cold: np.ndarray, n_chunks: int,
                                max_iter: int, out: BatchOutputs) -> None:
    """Independent frames split into ``n_chunks`` chunks run on numba's worker threads,
    one workspace per chunk. Results are identical to the serial loop: each frame's
    solve depends only on its own data and start."""
    nf = frames.ranges.shape[0]
    for ch in prange(n_chunks):
        solve_frames(pb, cfg, frames, U0, cold, False, max_iter, (nf * ch) // n_chunks,
                     (nf * (ch + 1)) // n_chunks, out)
