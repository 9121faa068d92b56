"""A quasi-static twist sweep: turn the clamp from angle to angle, wait for rest, write each state.

The folder a simulation writes (``out``):

* ``simulation.json``: the apparatus (the :class:`ctbundle.ModelParams` fields), the numerics (elements,
  time step, damping, contact stiffness, turn rate, the equilibrium tolerances) and the versions;
* ``simulation.csv``: one row per angle (:data:`SIMULATION_COLUMNS`);
* ``centrelines/theta_<deg>.csv``: each state's nodes (:func:`ctbundle.simulation.state_table`);
* ``checkpoint.npz``: the rods' full state at the last angle written, from which a second run with the
  same parameters goes on (an angle done is not redone).

Every file is written whole to a temporary name and then renamed, so an interrupted run leaves the
previous angle's files complete.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .._shared.columns import SIMULATION_COLUMNS
from ..model import ModelParams
from ._state import SPLINE_GAP, state_numbers, state_table

__all__ = ["simulate", "read_simulation", "Simulation", "SIMULATION_COLUMNS", "EQUILIBRIUM_TOLERANCES",
           "check_apparatus"]

# a state is at rest when every free node's residual force is below force_rel x the load per filament, the
# sliding clamp's below clamp_rel x the load, and the kinetic energy below kinetic_rel x load x d
EQUILIBRIUM_TOLERANCES = dict(force_rel=1e-4, clamp_rel=1e-4, kinetic_rel=1e-8)
# how often the hold checks for rest (s of simulated time), and the longest it waits
CHECK_EVERY_S = 0.05
MAX_HOLD_S = 10.0
TURN_RATE_DEG_PER_S = 45.0


def check_apparatus(params: ModelParams, elements: int) -> None:
    """Refuse an apparatus the rods cannot stand in, naming the option (a ValueError)."""
    n, d, R0 = params.n, params.d_0_mm, params.R_0_mm
    spacing = 2 * R0 * math.sin(math.pi / n)
    if d >= spacing:
        raise ValueError(f"--diameter {d:g}: {n} filaments of {d:g} mm on clamps of radius {R0:g} mm are only "
                         f"{spacing:.3g} mm apart, closer than a diameter; give a larger --clamp-radius, fewer "
                         f"--filaments or a smaller --diameter")
    if not params.F_1_N > 0:
        raise ValueError(f"--load {params.F_1_N:g}: the filaments must be pulled taut (a load above 0 N per "
                         f"filament); without it they are slack and buckle as the clamp turns")
    EA = 2.0 * params.mu_MPa * (1.0 + params.nu) * math.pi * d**2 / 4  # N (MPa x mm^2)
    if params.load_N / n >= 0.3 * EA:
        raise ValueError(f"--load {params.F_1_N:g}: {params.load_N / n:.3g} N per filament stretches them by more "
                         f"than 40% (E A = {EA:.3g} N), beyond the rods' stretch law; give a smaller --load "
                         f"(or --friction)")
    if not params.L_f_mm > 2 * d:
        raise ValueError(f"--filament-length {params.L_f_mm:g}: give a length of several diameters")
    if not (isinstance(elements, (int, np.integer)) and 10 <= elements <= 400):
        raise ValueError(f"--elements {elements!r}: give a whole number of elements per filament from 10 to 400")


def _rod_setup(params: ModelParams, elements: int):
    from ._rods import RodSetup

    E = 2.0 * params.mu_MPa * (1.0 + params.nu)  # MPa
    return RodSetup(n=params.n, R_0=params.R_0_mm * 1e-3, L_f=params.L_f_mm * 1e-3, d_0=params.d_0_mm * 1e-3,
                    E=E * 1e6, G=params.mu_MPa * 1e6, load=params.load_N, elements=int(elements))


def _meta(params: ModelParams, elements: int, turn_rate: float) -> dict:
    from . import _rods

    from importlib.metadata import version

    fields = {k: v for k, v in asdict(params).items() if k not in ("R_B_mm", "n_c")}
    return {"apparatus": fields, "load_N": params.load_N,
            "numerics": {"elements": int(elements), "time_step_s": _rods.TIME_STEP_40 * min(1.0, 40.0 / elements),
                         "density_scale": _rods.DENSITY_SCALE, "damping_per_s": _rods.DAMPING_PER_S,
                         "contact_diameter": "pre-stretched",
                         "contact_k_N_per_m": _rods.CONTACT_K_N_PER_M,
                         "contact_nu_N_s_per_m": _rods.CONTACT_NU_N_S_PER_M,
                         "contact_onset_m": _rods.CONTACT_ONSET_M, "turn_rate_deg_per_s": float(turn_rate),
                         "check_every_s": CHECK_EVERY_S, "max_hold_s": MAX_HOLD_S,
                         "equilibrium_tolerances": EQUILIBRIUM_TOLERANCES},
            "versions": {"ctbundle": version("ctbundle"), "pyelastica": version("pyelastica")}}


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".part")
    write(tmp)
    os.replace(tmp, path)


def _save_npz(path: Path, arrays: dict) -> None:
    with open(path, "wb") as f:  # a file, not a name: np.savez would add ".npz" to the temporary name
        np.savez(f, **arrays)


def _theta_name(theta_deg: float) -> str:
    return f"theta_{theta_deg:g}.csv"


def _angles(theta, most: int = 6) -> str:
    """Angles for a message: the first ``most`` of them, and "..." when there are more."""
    return ", ".join(f"{t:g}" for t in list(theta)[:most]) + (" ..." if len(theta) > most else "")


def _at_rest(eq: dict, params: ModelParams) -> bool:
    tol = EQUILIBRIUM_TOLERANCES
    per = params.load_N / params.n
    return (eq["residual_force_N"] < tol["force_rel"] * per and eq["clamp_residual_N"] < tol["clamp_rel"]
            * params.load_N and eq["kinetic_J"] < tol["kinetic_rel"] * params.load_N * params.d_0_mm * 1e-3)


def simulate(params: ModelParams, theta_deg, out, *, elements: int = 80,
             turn_rate_deg_per_s: float = TURN_RATE_DEG_PER_S, progress: bool = False) -> pd.DataFrame:
    """Twist n Cosserat rods between the clamps through the angles ``theta_deg``, one equilibrium each.

    The clamp at z = 0 turns at ``turn_rate_deg_per_s`` from one angle to the next (viscous damping),
    the other slides under the load ``n F_1 + F_mu`` (``params.load_N``); after each turn the rods are
    held (the same damping) until they are at rest (:data:`EQUILIBRIUM_TOLERANCES`, checked every 0.05 s
    of simulated time, for at most 10 s). A state that does not come to rest is written with
    ``equilibrium`` False and a warning.
    See :mod:`ctbundle.simulation._rods` for the mechanics and :mod:`ctbundle.simulation._state` for the
    numbers.

    Parameters
    ----------
    params : ModelParams
        The apparatus and filaments (n, R_0, L_f, d_0, mu, nu, F_1, F_mu).
    theta_deg : sequence of float
        Angles (degrees, >= 0), in any order: they are run in increasing order, each from the last.
    out : path
        The folder (see the module docstring). A folder holding a simulation with the same
        parameters is continued: its angles are not run again.
    elements : int
        Elements per filament (80: 2 mm, 0.8 d, at L_f = 162 mm). Straight elements cut inside a tight
        helix; where touching elements leave the smooth centrelines further apart than the contact
        tolerance (``spline_gap_mm`` above ``SPLINE_GAP`` d, as 40 elements do from about 360 deg) the
        sweep warns: more elements resolve it.
    turn_rate_deg_per_s : float
        How fast the clamp turns, in simulated time (quasi-static: the states at rest do not depend
        on it within the tolerances, 2026-12-21).
    progress : bool
        A progress bar over the angles.

    Returns
    -------
    DataFrame
        ``simulation.csv``: one row per angle (:data:`SIMULATION_COLUMNS`).

    Examples
    --------
    Two rods twisted to a right angle, lying on the hyperboloid (its waist R_0 cos(theta / 2) = 17.7 mm):

    >>> import ctbundle as cb
    >>> table = cb.simulate(cb.ModelParams(n=2, F_mu_N=0.0), [0, 90], "sim2", elements=16)
    >>> row = table.iloc[-1]
    >>> float(row.theta_deg), bool(row.equilibrium), round(float(row.R_g_mm), 1)
    (90.0, True, 17.7)
    """
    theta = np.unique(np.asarray(theta_deg, float))
    if theta.size == 0 or not np.all(np.isfinite(theta)) or theta.min() < 0:
        raise ValueError(f"--theta: give angles >= 0 degrees, got {list(np.asarray(theta_deg).ravel())}")
    if not turn_rate_deg_per_s > 0:
        raise ValueError(f"turn_rate_deg_per_s must be positive, got {turn_rate_deg_per_s!r}")
    check_apparatus(params, elements)
    out = Path(out)
    meta = _meta(params, elements, turn_rate_deg_per_s)
    meta_path, table_path, ckpt_path = out / "simulation.json", out / "simulation.csv", out / "checkpoint.npz"
    rows, saved = [], None
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("apparatus") != meta["apparatus"] or old.get("numerics") != meta["numerics"]:
            raise ValueError(f"{out}: holds a simulation with other parameters; choose another --out")
        if table_path.exists() and ckpt_path.exists():
            rows = pd.read_csv(table_path).to_dict("records")
            saved = dict(np.load(ckpt_path))
    elif out.exists() and any(out.iterdir()):
        raise ValueError(f"{out}: exists, is not empty and holds no simulation; choose another --out")
    (out / "centrelines").mkdir(parents=True, exist_ok=True)
    _write_atomic(meta_path, lambda p: p.write_text(json.dumps(meta, indent=2)))

    from ._rods import Apparatus

    apparatus = Apparatus(_rod_setup(params, elements))
    done = {round(float(r["theta_deg"]), 9) for r in rows}
    if saved is not None:
        apparatus.restore(saved)
    todo = [t for t in theta if round(float(t), 9) not in done and math.radians(t) >= apparatus.theta - 1e-12]
    skipped = [t for t in theta if round(float(t), 9) not in done and math.radians(t) < apparatus.theta - 1e-12]
    if skipped:
        warnings.warn(f"{out}: angles {_angles(skipped, len(skipped))} deg lie below the last state "
                      f"({math.degrees(apparatus.theta):g} deg) and are not run (the sweep only turns forward); "
                      f"run them into another --out", stacklevel=2)
    unresolved = []  # (theta, spline gap) of the states whose elements do not resolve the contacts
    backwards = []  # the states in which a filament runs back along z
    iterator = todo
    if progress:
        from tqdm import tqdm

        iterator = tqdm(todo, desc="simulating", unit="angle")
    for t in iterator:
        try:
            row, nodes = _one_angle(apparatus, params, float(t), turn_rate_deg_per_s)
        except FloatingPointError:
            raise ValueError(f"theta = {t:g} deg: the integration diverged (the rods' state is no longer finite); "
                             f"the angles before it are written in {out}") from None
        rows.append(row)
        table = nodes
        _write_atomic(out / "centrelines" / _theta_name(t), lambda p: table.to_csv(p, index=False, float_format="%.6f"))
        frame = pd.DataFrame(rows, columns=SIMULATION_COLUMNS).sort_values("theta_deg")
        _write_atomic(table_path, lambda p: frame.to_csv(p, index=False, float_format="%.6g"))
        _write_atomic(ckpt_path, lambda p: _save_npz(p, apparatus.state()))
        if row["turns_back"]:
            backwards.append(t)
        if row["spline_gap_mm"] > SPLINE_GAP * row["diameter_mm"]:
            unresolved.append((t, row["spline_gap_mm"]))
        if not row["equilibrium"]:
            warnings.warn(f"theta = {t:g} deg: the rods did not come to rest within {MAX_HOLD_S:g} s (residual "
                          f"force {row['residual_force_N']:.2g} N); the state is written with equilibrium = False",
                          stacklevel=2)
    if backwards:
        warnings.warn(f"{len(backwards)} states ({_angles(backwards)} deg): a filament runs back along the axis, "
                      f"so a slice crosses it twice (turns_back in simulation.csv): such a state is not rendered as "
                      f"a scored phantom", stacklevel=2)
    if unresolved:
        worst = max(g for _, g in unresolved)
        warnings.warn(f"{len(unresolved)} states ({_angles([t for t, _ in unresolved])} deg): the {elements} "
                      f"elements do not resolve the contacts (touching filaments' smooth centrelines up to "
                      f"{worst:.2f} mm apart, beyond "
                      f"{SPLINE_GAP:.0%} of d: a rendering shows them apart); run with more --elements",
                      stacklevel=2)
    return pd.DataFrame(rows, columns=SIMULATION_COLUMNS).sort_values("theta_deg").reset_index(drop=True)


def _one_angle(apparatus, params: ModelParams, theta_deg: float, turn_rate: float):
    """Turn to ``theta_deg``, hold until at rest (or the longest hold), read the state."""
    start = time.perf_counter()
    dt = apparatus.dt
    target = math.radians(theta_deg)
    steps = int(math.ceil(abs(math.degrees(target - apparatus.theta)) / turn_rate / dt))
    if steps:
        apparatus.run(steps, target)
    apparatus.theta = target
    check = max(1, int(round(CHECK_EVERY_S / dt)))
    held, at_rest = 0, False
    while True:
        apparatus.run(check)
        held += check
        eq = apparatus.equilibrium()
        at_rest = _at_rest(eq, params)
        if at_rest or held * dt >= MAX_HOLD_S:
            break
    energies = apparatus.energies()
    nodes = apparatus.positions() * 1e3
    diameters = 2e3 * apparatus.contact_radius
    table = state_table(nodes, diameters)
    numbers = state_numbers(table)
    row = {"theta_deg": theta_deg, "equilibrium": bool(at_rest), "torque_Nmm": 1e3 * apparatus.torque(0),
           "torque_sliding_Nmm": -1e3 * apparatus.torque(-1),
           **{k: v for k, v in numbers.items() if k in SIMULATION_COLUMNS},
           "E_stretch_mJ": 1e3 * energies["stretch_J"], "E_bend_mJ": 1e3 * energies["bend_J"],
           "E_twist_mJ": 1e3 * energies["twist_J"], "kinetic_J": eq["kinetic_J"],
           "residual_force_N": eq["residual_force_N"], "clamp_residual_N": eq["clamp_residual_N"],
           "steps": steps + held, "wall_s": time.perf_counter() - start}
    return row, table


@dataclass(frozen=True)
class Simulation:
    """A simulation folder read back: its table, parameters and the states' centrelines."""

    folder: Path
    table: pd.DataFrame
    params: ModelParams
    meta: dict = field(repr=False)

    def centrelines(self, theta_deg: float, *, allow_unconverged: bool = False) -> pd.DataFrame:
        """The state at ``theta_deg`` (:func:`ctbundle.simulation.state_table`'s table); a ValueError where
        there is none, or (unless ``allow_unconverged``) where it did not come to rest."""
        row = self.table[np.isclose(self.table.theta_deg, theta_deg, atol=1e-6)]
        if row.empty:
            t = self.table.theta_deg
            have = ", ".join(f"{v:g}" for v in t) if len(t) <= 12 else \
                f"{len(t)} states from {t.min():g} to {t.max():g}, listed in simulation.csv"
            raise ValueError(f"--theta {theta_deg:g}: {self.folder} has no state at that angle (it has {have} deg)")
        if not bool(row.equilibrium.iloc[0]) and not allow_unconverged:
            raise ValueError(f"--theta {theta_deg:g}: the state in {self.folder} did not come to rest (equilibrium "
                             f"False in simulation.csv); it cannot stand for an equilibrium")
        return pd.read_csv(self.folder / "centrelines" / _theta_name(float(row.theta_deg.iloc[0])))


def read_simulation(folder) -> Simulation:
    """A folder :func:`simulate` wrote, read back.

    Parameters
    ----------
    folder : path
        The ``out`` folder of :func:`simulate` (or ``ctbundle simulate --out``).

    Returns
    -------
    Simulation
        Its table, its :class:`ctbundle.ModelParams`, its metadata and a reader of each state's centrelines;
        a ValueError naming what is missing where the folder holds no simulation.

    Examples
    --------
    >>> import ctbundle as cb
    >>> _ = cb.simulate(cb.ModelParams(n=2, F_mu_N=0.0), [0, 45], "sim3", elements=16)
    >>> sim = cb.read_simulation("sim3")
    >>> sim.params.n, len(sim.centrelines(45)), sorted(sim.centrelines(45).columns)[:3]
    (2, 34, ['diameter_mm', 'filament', 'node'])
    """
    folder = Path(folder)
    meta_path, table_path = folder / "simulation.json", folder / "simulation.csv"
    if not meta_path.is_file() or not table_path.is_file():
        raise ValueError(f"{folder}: no simulation.json and simulation.csv here; run `ctbundle simulate --out "
                         f"{folder}` first")
    meta = json.loads(meta_path.read_text())
    table = pd.read_csv(table_path)
    params = ModelParams(**meta["apparatus"])
    return Simulation(folder=folder, table=table, params=params, meta=meta)
