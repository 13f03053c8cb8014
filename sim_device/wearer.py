"""A simulated wearer whose body differs from the body file: the true body of a session.

Every wearer has other limb lengths, the harness puts the anchors a little elsewhere
each time, and every radio has its own antenna delay. ``uwb-sim --wearer-perturb``
draws such a wearer from the body file (seeded) and simulates it, while the gateway
keeps the file's (nominal) body; ``--wearer-out`` writes the true body so tests and
benchmarks can compare a calibration with it.

:class:`WearerPerturbation` (all draws uniform, independent, from one generator in a
fixed order: limbs, anchors, receive delays, transmit delays):

* ``limbs`` (m): each limb length changes by U(−limbs, +limbs);
* ``anchors`` (m): each anchor moves by a distance U(0, anchors) in a uniformly random
  direction; the fixed joints stay (they define the frame);
* ``rx_delays`` (ticks): each anchor's receive delay changes by U(−rx_delays, +rx_delays);
* ``tx_delays`` (ticks): each agent's transmit delay likewise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from sim_device.errors import ConfigError
from solver.body import Body
from solver.errors import BodyError

#: Keys of the ``--wearer-perturb`` specification, in the order they are drawn.
PERTURB_KEYS = ("limbs", "anchors", "rx_delays", "tx_delays")
#: Tag of the wearer's random stream (apart from the hub's, which spawn from the seed).
_STREAM = 0x57EA
#: Shorthand: ``delays=X`` sets both ``rx_delays`` and ``tx_delays``.
BOTH_DELAYS = "delays"


@dataclass(frozen=True)
class WearerPerturbation:
    """How far the wearer may differ from the body file (see the module docstring).

    Raises:
        ConfigError: a value is negative or not finite (named).
    """

    limbs: float = 0.0
    anchors: float = 0.0
    rx_delays: float = 0.0
    tx_delays: float = 0.0

    def __post_init__(self) -> None:
        for key in PERTURB_KEYS:
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"wearer perturbation {key}: {v} must be a finite number ≥ 0")

    @classmethod
    def parse(cls, text: str) -> WearerPerturbation:
        """From ``"limbs=0.02,anchors=0.01,delays=25"`` (m, m, ticks; ``delays`` sets both
        delay kinds, ``rx_delays`` / ``tx_delays`` one).

        Raises:
            ConfigError: an unknown key, a missing ``=`` or a value that is not a number.
        """
        values: dict[str, float] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            key, sep, val = part.partition("=")
            key = key.strip().replace("-", "_")
            if not sep:
                raise ConfigError(f"wearer perturbation {part!r}: expected KEY=VALUE")
            if key not in (*PERTURB_KEYS, BOTH_DELAYS):
                raise ConfigError(f"wearer perturbation {key!r}: unknown key; choose from "
                                  f"{', '.join((*PERTURB_KEYS, BOTH_DELAYS))}")
            try:
                v = float(val)
            except ValueError:
                raise ConfigError(
                    f"wearer perturbation {key}: {val!r} is not a number") from None
            for k in ((("rx_delays", "tx_delays")) if key == BOTH_DELAYS else (key,)):
                values[k] = v
        return cls(**values)

    def apply(self, body: Body, seed: int) -> Body:
        """The wearer drawn from ``body`` with generator seed ``seed``.

        Raises:
            ConfigError: the drawn body is invalid (e.g. a limb length perturbation
                larger than the limb).
        """
        rng = np.random.default_rng([seed, _STREAM])
        dl = rng.uniform(-self.limbs, self.limbs, body.n_agents)
        direction = rng.normal(size=(body.n_anchors, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        move = direction * rng.uniform(0.0, self.anchors, body.n_anchors)[:, None]
        drx = rng.uniform(-self.rx_delays, self.rx_delays, body.n_anchors)
        dtx = rng.uniform(-self.tx_delays, self.tx_delays, body.n_agents)
        anchors = tuple(
            replace(a, position_m=_vec3(np.asarray(a.position_m) + move[i]),
                    rx_delay_ticks=float(a.rx_delay_ticks + drx[i]))
            for i, a in enumerate(body.anchors))
        agents = tuple(
            replace(a, length_m=float(a.length_m + dl[j]),
                    tx_delay_ticks=float(a.tx_delay_ticks + dtx[j]))
            for j, a in enumerate(body.agents))
        try:
            return replace(body, anchors=anchors, agents=agents,
                           description=f"simulated wearer of {body.name} (seed {seed})")
        except BodyError as exc:
            raise ConfigError(f"wearer perturbation gives an invalid body: {exc}") from exc


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
