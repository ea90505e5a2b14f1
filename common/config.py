"""The one configuration loader: TOML file + command-line overrides into frozen dataclasses.

Every field carries its unit, default and a one-line description in its metadata; ``scdmpc config``
prints them (see :func:`describe`). Units are in the field names (``dt_s``, ``radius_m``).

Overrides use dotted names, ``section.field=value`` (for example ``controller.horizon_steps=12``),
and are parsed with the field's type. Unknown sections, unknown fields, wrong types and values out
of range raise :class:`common.errors.ConfigError` with a message that says what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from common.errors import ConfigError


def _f(default: Any, unit: str, doc: str, *, lo: float | None = None, hi: float | None = None,
       choices: tuple[str, ...] | None = None) -> Any:
    meta = {"unit": unit, "doc": doc, "lo": lo, "hi": hi, "choices": choices}
    if isinstance(default, (list, tuple)):
        return dataclasses.field(default=tuple(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class VehicleConfig:
    """CPM Lab µCar (1:18) parameters, DESIGN.md §5."""

    length_m: float = _f(0.22, "m", "footprint length", lo=0.01)
    width_m: float = _f(0.107, "m", "footprint width", lo=0.01)
    wheelbase_m: float = _f(0.15, "m", "distance front to rear axle", lo=0.01)
    rear_axle_to_cg_m: float = _f(0.075, "m", "distance rear axle to centre of gravity (l_r)", lo=0.0)
    max_speed_mps: float = _f(0.8, "m/s", "largest commanded speed", lo=0.01)
    min_speed_mps: float = _f(0.0, "m/s", "smallest commanded speed (0: no reversing)", lo=-1.0)
    max_steering_rad: float = _f(0.5, "rad", "largest steering angle magnitude (the µCar turns as tightly as 0.557 rad; "
                                 "0.5 leaves its trajectory controller room to correct)", lo=0.01, hi=1.4)
    max_acceleration_mps2: float = _f(0.64, "m/s^2", "limit of the commanded-speed rate", lo=0.01)
    max_steering_rate_radps: float = _f(2.0, "rad/s", "limit of the steering-angle rate", lo=0.01)


@dataclass(frozen=True)
class ControllerConfig:
    """MPC problem (paper eq. 1) and SCDMPC protocol (Alg. 2 and 3) settings."""

    dt_s: float = _f(0.2, "s", "sample period of the controller", lo=0.01, hi=2.0)
    horizon_steps: int = _f(15, "steps", "prediction horizon N_p (= control horizon N_u)", lo=2, hi=100)
    position_weight: float = _f(10.0, "1/m^2", "stage weight on squared position error", lo=0.0)
    yaw_weight: float = _f(1.0, "1", "stage weight on squared yaw error", lo=0.0)
    speed_weight: float = _f(1.0, "s^2/m^2", "stage weight on squared speed error", lo=0.0)
    terminal_factor: float = _f(5.0, "1", "terminal cost = factor x stage cost", lo=0.0)
    speed_rate_weight: float = _f(2.0, "s^2/m^2", "weight on squared change of commanded speed", lo=0.0)
    steering_rate_weight: float = _f(0.5, "1/rad^2", "weight on squared change of steering", lo=0.0)
    neighbour_weight: float = _f(1.0, "1", "cost weight w_{i->j} of a neighbour's terms (own: 1)", lo=0.0)
    safety_distance_m: float = _f(0.25, "m", "minimum centre distance of two vehicles", lo=0.0)
    safety_margin_m: float = _f(0.02, "m", "added to the safety distance inside the OCP", lo=0.0)
    obstacle_slots: int = _f(2, "1", "non-neighbour vehicles avoided as predicted obstacles", lo=0, hi=8)
    obstacle_penalty: float = _f(1000.0, "1/m^2", "weight of the obstacle slack (soft constraint)", lo=0.0)
    solver: str = _f("auto", "-", "NLP solver: auto (fatrop for the committed variant's OCPs; others fatrop up to "
                     "solver_fatrop_max_vehicles, else ipopt), fatrop, ipopt",
                     choices=("auto", "fatrop", "ipopt"))
    solver_fatrop_max_vehicles: int = _f(6, "vehicles", "auto: the largest problem of the paper variant and CMPC solved "
                                         "with fatrop (beyond it, ipopt)",
                                         lo=1, hi=64)
    solver_mu_init: float = _f(1e-2, "1", "initial barrier parameter of the interior-point solver", lo=1e-12, hi=1.0)
    solver_bound_push: float = _f(1e-4, "1", "how far the solver moves the initial guess inside the bounds (bound_push; "
                                  "ipopt: bound_frac too)", lo=1e-12, hi=0.5)
    solver_acceptable_tolerance: float = _f(1e-4, "1", "ipopt: an iterate within this (for several iterations) counts "
                                            "as converged", lo=1e-12)
    solver_max_iter: int = _f(100, "1", "iteration limit of the NLP solver", lo=1)
    solver_tolerance: float = _f(1e-5, "1", "KKT tolerance of the NLP solver (fatrop's 1e-8 default stalls near the optimum)",
                                 lo=1e-12)
    compiled_solvers: str = _f("cached", "-", "compiled NLP solvers (agent/solvers.py): off (interpreted), cached (compiled "
                               "where the cache holds them, else interpreted), build (compile missing ones first; "
                               "scdmpc build-solvers)", choices=("off", "cached", "build"))
    solver_cache_dir: str = _f("", "path", "where compiled solvers are kept (empty: $XDG_CACHE_HOME/scdmpc/solvers, "
                               "else ~/.cache/scdmpc/solvers)")
    solver_jit_flags: str = _f("-O2", "-", "C compiler flags of compiled solvers, space-separated (part of the cache key)")
    sync_rule: str = _f("owner", "-", "synchronization weights: owner (exact in 2 rounds) or metropolis (iterative)",
                        choices=("owner", "metropolis"))
    sync_tolerance: float = _f(5e-4, "m, rad, m/s", "copies of a plan agree when every entry differs by at most this", lo=1e-12)
    max_sync_rounds: int = _f(80, "rounds", "synchronization rounds per outer iteration before giving up", lo=1)
    max_outer_iterations: int = _f(6, "1", "solve-synchronize-check iterations per step (Alg. 3)", lo=1)
    variant: str = _f("committed", "-", "committed (default: agents re-plan in a per-step priority order against the plans "
                      "every vehicle committed to, safe by construction; docs/controller.md) or paper (the paper's Alg. 3: "
                      "synchronize, check, re-plan; the component brakes when the outer iterations do not agree)",
                      choices=("committed", "paper"))
    committed_tube_m: float = _f(0.2, "m", "committed: a new plan keeps within this of the vehicle's committed plan at every "
                                 "sample (vehicles whose committed plans stay 2x this plus d_safe apart re-plan in parallel)",
                                 lo=0.01, hi=2.0)
    committed_robust_steps: int = _f(4, "1", "committed: over this many first periods a new plan also keeps the safety "
                                     "distance to the committed plans of its cluster and of the clusters before it (any "
                                     "vehicle may stay on its committed plan when a message or command comes late)",
                                     lo=0, hi=50)
    committed_turns_steps: int = _f(10, "steps", "committed: after a deadline miss (a message waited for in vain), the "
                                    "agent's conflict component takes turns (one vehicle re-plans per step, alone, nobody waits) for this many steps",
                                    lo=0, hi=100_000)
    committed_broken_alike: bool = _f(True, "-", "committed: taking turns, a broken group (vehicles whose plans in force "
                                          "part only over the robust window) is solved by every member alike, with no message "
                                          "within the step, where the members hear the same vehicles and had the same references; "
                                          "false: its leader solves it and sends the plans")
    committed_alike_max: int = _f(12, "vehicles", "committed: a cluster of 2 up to this many vehicles is solved by every "
                                  "member alike (no leader's plans to wait for: one round less, at the cost of every member "
                                  "solving it), where its members hear the same vehicles and had the same references; a larger "
                                  "one, or 0: its leader solves it and sends the plans", lo=0, hi=20)
    committed_alike_budget: float = _f(0.6, "1", "committed, real-time clock: an agent whose step (state list to command) "
                                       "took longer than this fraction of the period says in its commits that it has no time "
                                       "to solve its cluster alike, and its cluster is led, for committed_alike_holdoff_steps "
                                       "steps (doubled each time a try fails again); 10: never", lo=0.05, hi=10.0)
    committed_alike_holdoff_steps: int = _f(25, "steps", "committed, real-time clock: how long an agent over "
                                            "committed_alike_budget stays led before it tries solving alike again (the first "
                                            "time; doubled with each failed try)", lo=1, hi=100_000)
    committed_alike_agents_per_core: float = _f(2.0, "1", "committed, real-time clock: an agent whose machine runs more "
                                                "agents than this per core, times lab.time_scale, starts led (the first steps "
                                                "are the heaviest) and tries solving alike after committed_alike_holdoff_steps",
                                                lo=0.0, hi=1000.0)
    committed_wait_depth: int = _f(0, "clusters", "committed: 0: a cluster waits for the new plans of the conflicting "
                                   "clusters with a smaller leader (chains grow with the fleet); D > 0: clusters wait in "
                                   "the order of their colours in the graph of conflicting clusters, no chain is longer "
                                   "than D clusters, and a component with more colours re-plans D of them per step, in "
                                   "turn (the others keep their committed plans): rounds that do not grow with the "
                                   "fleet, at a cost in reach (docs/results.md §20)", lo=0, hi=100)
    committed_copies: int = _f(2, "1", "committed: every commit and cluster message is sent this many times (a lost copy "
                               "costs nothing while another arrives)", lo=1, hi=5)
    committed_resend_copies: int = _f(4, "1", "committed: every request for a lost commit and every answer to it is sent "
                                      "this many times (they are rare, and both must arrive)", lo=1, hi=8)
    committed_ask_plans: bool = _f(True, "-", "committed: a member of a led cluster that gets its leader's commit of the "
                                   "step and not its plans (lost in every copy) asks the leader for them, in "
                                   "committed_resend_copies copies, instead of waiting until the deadline")
    committed_slots: int = _f(6, "1", "committed: the nearest conflicting vehicles' plans are hard constraints of the OCP "
                              "(every plan is verified against all of them afterwards)", lo=1, hi=16)
    committed_arrival_m: float = _f(0.6, "m", "committed: a vehicle this close to its goal along its path is arriving ...",
                                    lo=0.0)
    committed_arrival_weight: float = _f(10.0, "1", "... and its terms weigh this much in its cluster's cost (the others: 1)",
                                         lo=0.0)
    committed_side_starts_max: int = _f(6, "vehicles", "committed: where the plans from the committed ones brake a vehicle whose "
                                        "reference meets another's head-on, or that starts in another's way (each ahead of "
                                        "the other, closer than the conflict threshold), a cluster of 2 up to this many "
                                        "vehicles also solves its OCP from two more starts, its committed plans shifted "
                                        "sideways (all to the left, all to the right), and takes the verified plans of lowest "
                                        "cost; 0 or 1: off", lo=0)
    committed_side_start_gain: float = _f(0.01, "1", "committed: a sideways start's plan replaces the committed start's only "
                                          "if its cost is lower by more than this fraction (the same optimum found "
                                          "again is not a new decision)", lo=0.0, hi=1.0)
    committed_front_clearance_m: float = _f(0.15, "m", "committed: where a plan ends (at rest), the point this far ahead of "
                                            "each vehicle that is not arriving keeps the safety distance from where each standing "
                                            "vehicle stands (or what its committed plan leaves of it): a forward-only vehicle "
                                            "that stops with its nose against another cannot drive on; 0: off", lo=0.0, hi=1.0)
    plan_anchor_m: float = _f(0.02, "m", "committed: a standing vehicle (its committed plan at rest) within this of where "
                              "that plan has it plans on from there, not from its measured pose (re-planned from the "
                              "measured pose, a standing forward-only vehicle creeps forward with the positioning "
                              "noise); 0: always from the measured pose", lo=0.0)
    plan_tolerance_m: float = _f(0.1, "m", "committed: a vehicle farther than this from where its committed plan says is "
                                 "off its plan (its plan is void; the others near it hold theirs)", lo=0.0)
    committed_cluster_max: int = _f(6, "vehicles", "committed: conflicting vehicles are planned together in clusters (one "
                                    "cooperative OCP, solved by the cluster's smallest id); a conflict component larger "
                                    "than committed_component_max is split into clusters of at most this many", lo=1, hi=12)
    committed_component_max: int = _f(12, "vehicles", "committed: a conflict component of at most this many vehicles is one "
                                      "cluster (a dense conflict split in two can park both halves: the swaps of 9-12)",
                                      lo=1, hi=12)
    dynamics_tolerance_m: float = _f(0.05, "m", "synchronized plan vs rollout of its inputs (safety is checked on the rollout)", lo=0.0)
    deadline_fraction: float = _f(0.9, "1", "real time: an agent answers within this fraction of dt_s from the state list's send time, less its WiFi delay (assumed the same back)", lo=0.05, hi=1.0)


@dataclass(frozen=True)
class CouplingConfig:
    """Coupling graph, DESIGN.md §3.6."""

    radius_m: float = _f(1.5, "m", "vehicles closer than this are candidates for coupling", lo=0.0)
    max_degree: int = _f(3, "1", "largest number of neighbours of one agent", lo=0)
    obstacle_radius_m: float = _f(2.5, "m", "non-neighbours closer than this are avoided as obstacles", lo=0.0)


@dataclass(frozen=True)
class ScenarioConfig:
    """Formation scenario (DESIGN.md §5) and reference generation."""

    area_m: tuple[float, float] = _f((4.0, 4.0), "m", "driving area width, height (origin lower left)")
    reference_speed_mps: float = _f(0.5, "m/s", "speed at which the reference path is sampled", lo=0.01)
    reference_deceleration_mps2: float = _f(0.3, "m/s^2", "reference slows to 0 at the goal with this", lo=0.01)
    turning_radius_m: float = _f(0.5, "m", "Dubins turning radius", lo=0.05)
    min_start_separation_m: float = _f(0.6, "m", "smallest distance between two random start positions", lo=0.0)
    start_margin_m: float = _f(0.3, "m", "random starts keep this distance from the area border", lo=0.0)
    start_band_top_m: float = _f(2.6, "m", "random starts lie below this y", lo=0.0)
    path_margin_m: float = _f(0.1, "m", "generated reference paths stay this far inside the area", lo=0.0)
    goal_y_m: float = _f(3.6, "m", "y of the formation row", lo=0.0)
    goal_spacing_m: float = _f(0.4, "m", "largest lateral spacing of the formation", lo=0.05)
    goal_margin_m: float = _f(0.3, "m", "formation row keeps this distance from the side borders", lo=0.0)
    approach_m: float = _f(0.4, "m", "straight final approach of generated paths", lo=0.0)
    goal_tolerance_m: float = _f(0.05, "m", "a vehicle is at its goal within this distance", lo=0.0)
    goal_tolerance_rad: float = _f(0.1, "rad", "... and this yaw error", lo=0.0)
    replan_after_s: float = _f(2.0, "s", "a vehicle resting at the end of its path outside the goal tolerance this long "
                               "gets a new reference path from where it stands (committed variant; 0: never)", lo=0.0, hi=600.0)
    replan_off_path_m: float = _f(0.3, "m", "a vehicle farther than this from its reference path (where its progress is) "
                                  "gets a new reference path from where it stands, e.g. one that cut across a loop of its "
                                  "path (committed variant; 0: never)", lo=0.0, hi=10.0)
    yield_clearance_m: float = _f(0.27, "m", "committed variant: where the rest of a vehicle's path passes closer than this "
                                  "to two goals (a gap that two parked vehicles close), their vehicles wait clear of its "
                                  "path until it has passed (a parked vehicle cannot back out of the way; 0: never wait)",
                                  lo=0.0, hi=2.0)
    yield_patience_s: float = _f(5.0, "s", "... unless the other has not progressed 5 cm along its path for this long "
                                 "(a vehicle stuck elsewhere is not waited for)", lo=0.0, hi=3600.0)
    start_head_on_m: float = _f(0.0, "m", "committed variant: where the first stretches this long of two vehicles' "
                                "reference paths meet head-on (closer than start_head_on_clearance_m, more than 120 degrees "
                                "apart, at points both reach within start_head_on_lag_m of each other), the larger id takes "
                                "the shortest of its other Dubins paths, inside the area and at most start_head_on_detour_m "
                                "longer, that meet the fewest (two forward-only vehicles that meet nose to nose cannot "
                                "leave; 0, the default: never; 1 m resolves such a pair, but the formations of 16 and 20 "
                                "reach 6/10 and 5/10 with it, docs/results.md §27)", lo=0.0, hi=10.0)
    start_head_on_clearance_m: float = _f(0.45, "m", "... closer than this", lo=0.0, hi=2.0)
    start_head_on_detour_m: float = _f(1.5, "m", "... at most this much longer than its shortest path (a loop through "
                                       "the others' starts makes more conflicts than it removes)", lo=0.0, hi=100.0)
    start_head_on_lag_m: float = _f(0.3, "m", "... at points both reach within this distance of each other", lo=0.0,
                                    hi=10.0)
    deadlock_window_s: float = _f(5.0, "s", "a vehicle off its goal that has not moved for this long is in a deadlock",
                                  lo=0.2, hi=3600.0)
    deadlock_motion_m: float = _f(0.02, "m", "... moved: left a circle of this radius around where it stands", lo=0.0,
                                  hi=1.0)


@dataclass(frozen=True)
class SimConfig:
    """Plant and run settings."""

    duration_s: float = _f(40.0, "s", "simulated time of a run (it ends earlier once in formation)", lo=0.01,
                           hi=86400.0)
    plant_substeps: int = _f(10, "1", "plant integration sub-steps per controller period (50 Hz at 0.2 s)", lo=1)
    command_timeout_s: float = _f(3.0, "s", "a vehicle with no new command for this long brakes (committed variant: at "
                                  "least the plans' length, horizon_steps x dt_s, so that it drives its last plan, which "
                                  "ends at rest and which everyone keeps to, to its end)", lo=0.0, hi=60.0)
    stop_deceleration_mps2: float = _f(0.64, "m/s^2", "braking of a vehicle whose agent is gone and that follows no "
                                       "valid command (one that follows a command drives it to its end, at rest)",
                                       lo=0.01, hi=50.0)
    stop_at_formation: bool = _f(True, "-", "end the run as soon as the formation is reached")
    timing: str = _f("auto", "-", "in-process runs and the fleet's simulated clock: ideal (in-process: no network, each "
                     "controller's computation measured; the fleet: the delays emulated on the wall clock, decisions as "
                     "without them), modelled (the [network] delays, jitter and loss and a modelled computation time, "
                     "on the simulated time line: the same decisions on every machine, in-process and in the fleet) or "
                     "auto (modelled if [network] has any delay, jitter or loss); the real-time clock ignores it",
                     choices=("auto", "ideal", "modelled"))
    compute_base_ms: float = _f(3.0, "ms", "modelled timing: computation time of each activation of a controller (a "
                                "message or state list handled) besides its solves (profiles: 3.4 ms of Python per "
                                "4-vehicle agent step)", lo=0.0, hi=10_000.0)
    compute_per_work_us: float = _f(5.2, "us", "modelled timing: computation time per solver iteration and decision "
                                    "variable (ipopt; fatrop counts 0.35 of it), measured on this project's OCPs",
                                    lo=0.0, hi=10_000.0)


MAX_LINK_DELAY_MS = 10_000.0  # a link delay or jitter beyond 10 s is an input error, not an experiment
LINK_NAME = re.compile(r"^(wifi:\d+|eth:\d+->\d+)$")


@dataclass(frozen=True)
class LinkSettings:
    """delay_ms [ms] mean one-way delay, jitter_ms [ms] its standard deviation, loss [0..1]."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0

    @staticmethod
    def parse(data: Any, where: str, base: LinkSettings | None = None) -> LinkSettings:
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a table with delay_ms, jitter_ms, loss")
        unknown = set(data) - {"delay_ms", "jitter_ms", "loss"}
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; expected delay_ms, jitter_ms, loss")
        values = {}
        for k, v in data.items():
            if isinstance(v, str):
                try:
                    v = float(v)
                except ValueError:
                    raise ConfigError(f"{where}.{k}: expected a number, got {v!r}") from None
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"{where}.{k}: expected a non-negative number, got {v!r}")
            if k == "loss" and v > 1:
                raise ConfigError(f"{where}.loss: expected a probability in [0, 1], got {v}")
            if k != "loss" and v > MAX_LINK_DELAY_MS:
                raise ConfigError(f"{where}.{k}: expected at most {MAX_LINK_DELAY_MS:g} ms, got {v:g}")
            values[k] = float(v)
        return replace(base or LinkSettings(), **values)


@dataclass(frozen=True)
class NetworkConfig:
    """Defaults for all WiFi and all Ethernet links, per-link overrides, and the random seed."""

    wifi: LinkSettings = field(default_factory=LinkSettings)
    eth: LinkSettings = field(default_factory=LinkSettings)
    links: dict[str, LinkSettings] = field(default_factory=dict)
    seed: int = 0

    @staticmethod
    def parse(data: dict[str, Any] | None) -> NetworkConfig:
        """Parse a TOML ``[network]`` table: ``wifi``/``eth`` tables, ``links`` table, ``seed``."""
        data = data or {}
        if not isinstance(data, dict):
            raise ConfigError("[network]: expected a table")
        unknown = set(data) - {"wifi", "eth", "links", "seed"}
        if unknown:
            raise ConfigError(f"[network]: unknown key(s) {', '.join(sorted(unknown))}; expected wifi, eth, links, seed")
        wifi = LinkSettings.parse(data.get("wifi", {}), "network.wifi")
        eth = LinkSettings.parse(data.get("eth", {}), "network.eth")
        links = {}
        raw_links = data.get("links", {})
        if not isinstance(raw_links, dict):
            raise ConfigError("network.links: expected a table of link name -> settings")
        for name, settings in raw_links.items():
            if not LINK_NAME.match(name):
                raise ConfigError(f"network.links: link name {name!r}: expected wifi:<i> or eth:<q>-><j>")
            base = wifi if name.startswith("wifi") else eth
            links[name] = LinkSettings.parse(settings, f"network.links.{name!r}", base)
        seed = data.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"network.seed: expected an integer, got {seed!r}")
        return NetworkConfig(wifi=wifi, eth=eth, links=links, seed=seed)

    def to_dict(self) -> dict[str, Any]:
        def d(s: LinkSettings) -> dict[str, float]:
            return {"delay_ms": s.delay_ms, "jitter_ms": s.jitter_ms, "loss": s.loss}

        return {"wifi": d(self.wifi), "eth": d(self.eth), "links": {k: d(v) for k, v in self.links.items()},
                "seed": self.seed}


@dataclass(frozen=True)
class LabConfig:
    """The lab simulator: step clock (DESIGN.md §4, Time)."""

    clock: str = _f("simulated", "-", "simulated (waits for every agent) or realtime (wall-clock periods)",
                    choices=("simulated", "realtime"))
    time_scale: float = _f(1.0, "1", "real time only: wall seconds per simulated second (2 = half speed)", lo=0.01,
                           hi=100.0)
    ready_timeout_s: float = _f(60.0, "s", "how long the launcher waits for every process to come up; while agents build "
                                   "their solvers, for the next one to be built (the real-time clock: also for step 0)",
                             lo=0.1, hi=3600.0)
    step_timeout_s: float = _f(2.0, "s", "simulated clock: an agent still waiting for a neighbour after this falls back",
                               lo=0.01, hi=600.0)
    agent_start: str = _f("fork", "-", "fleet: how the launcher starts the agents of the lab's machine: fork (one "
                          "process builds the solvers once and forks every agent from it, so they share that build; "
                          "agent/forkhost.py) or spawn (each agent a fresh interpreter that builds its own); agents on "
                          "other hosts are always spawned", choices=("fork", "spawn"))
    untimed_first_step: bool = _f(True, "-", "real time (and in-process modelled timing): start the clock once every "
                                  "agent has answered step 0")
    wifi_copies: int = _f(3, "1", "every state list (the lab) and every command (the agents) is sent this many times over "
                          "its WiFi link, each copy delayed and lost on its own; the receiver takes the first (a lost "
                          "copy costs nothing while another arrives)", lo=1, hi=5)
    inbox_capacity: int = _f(20000, "messages", "the lab's inbox; samples beyond it are dropped and counted (inbox_full)",
                             lo=100, hi=10_000_000)
    agent_inbox_capacity: int = _f(5000, "messages", "each agent process's inbox; samples beyond it are dropped and counted",
                                   lo=100, hi=10_000_000)
    inbox_max_mb: float = _f(64.0, "MB", "bytes a process's inbox may hold (lab and each agent); samples beyond are "
                             "dropped and counted (inbox_full)", lo=1.0, hi=4096.0)
    max_message_kb: float = _f(1024.0, "kB", "largest message a process takes; larger ones are dropped unread and "
                               "counted (oversized)", lo=16.0, hi=65536.0)
    network: str = _f("fabric", "-", "fleet: fabric (the lab relays the agents' messages over emulated Ethernet links: "
                      "delays, loss, netem) or direct (the agents send each message straight to its receivers through "
                      "Zenoh, on the links' keys; the lab records them and emulates the WiFi only)",
                      choices=("fabric", "direct"))
    access_control: bool = _f(True, "-", "fleet: the router authenticates every process with per-run credentials "
                              "(DIR/credentials/, mode 600) and lets each agent publish only its own keys and subscribe "
                              "only to its own state and links (common/access.py); false: anyone who reaches the "
                              "router may publish anything (receivers still check every message)")
    lease_s: float = _f(3.0, "s", "fleet: a process or host silent this long is lost (the Zenoh session lease; "
                        "liveliness tokens of a crashed process go at once)", lo=0.5, hi=60.0)
    plant: str = _f("cpm", "-", "the vehicles: cpm (the CPM Lab's µCar: identified dynamics with a 0.46 s speed lag and "
                    "asymmetric steering, 80 ms actuator delay, a 50 Hz mid-level controller tracking the commanded "
                    "trajectory, localization noise and latency; lab_sim/cpm.py) or ideal (the controller's own model, "
                    "the command's inputs at once, exact states: the paper's setting)", choices=("cpm", "ideal"))
    localization_noise_m: float = _f(0.002, "m", "cpm plant: positioning error of x and y, uniform within +-this (the CPM "
                                     "Lab's simulated IPS)", lo=0.0, hi=0.5)
    localization_noise_rad: float = _f(0.01, "rad", "cpm plant: positioning error of the yaw, uniform within +-this",
                                       lo=0.0, hi=1.0)
    localization_latency_ms: float = _f(20.0, "ms", "cpm plant: a state list carries the poses measured this long before "
                                        "the step starts (one 50 Hz vehicle period: the vehicle's latest report)",
                                        lo=0.0, hi=1000.0)
    localization_seed: int = _f(0, "1", "cpm plant: seed of the positioning and the vehicles' sensor noise", lo=0)
    footprint_offset_m: float = _f(0.006, "m", "cpm plant: the footprint's centre lies this far ahead of the pose "
                                   "(collisions are footprint overlaps)", lo=-0.2, hi=0.2)


@dataclass(frozen=True)
class Config:
    vehicle: VehicleConfig = dataclasses.field(default_factory=VehicleConfig)
    controller: ControllerConfig = dataclasses.field(default_factory=ControllerConfig)
    coupling: CouplingConfig = dataclasses.field(default_factory=CouplingConfig)
    scenario: ScenarioConfig = dataclasses.field(default_factory=ScenarioConfig)
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    lab: LabConfig = dataclasses.field(default_factory=LabConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: (self.network.to_dict() if f.name == "network" else _section_dict(getattr(self, f.name)))
                for f in fields(self)}


def _section_dict(section: Any) -> dict[str, Any]:
    out = {}
    for f in fields(section):
        v = getattr(section, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def _coerce(section: str, f: dataclasses.Field, value: Any) -> Any:
    where = f"{section}.{f.name}"
    meta = f.metadata
    typ = f.type if isinstance(f.type, str) else f.type.__name__
    if typ == "bool":
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            value = value.lower() in ("true", "1")
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if typ == "int":
        if isinstance(value, str):
            try:
                value = int(value)
            except ValueError:
                raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
    elif typ == "float":
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        value = float(value)
    elif typ == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{where}: expected one of {', '.join(meta['choices'])}, got {value!r}")
        return value
    elif typ.startswith("tuple"):
        if isinstance(value, str):
            value = [v for v in value.replace("[", "").replace("]", "").split(",") if v.strip()]
        try:
            value = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a list of two numbers, got {value!r}") from None
        if len(value) != 2 or not all(math.isfinite(v) and v > 0 for v in value):
            raise ConfigError(f"{where}: expected two positive numbers [width, height], got {list(value)}")
        return value
    lo, hi = meta.get("lo"), meta.get("hi")
    unit = "" if meta["unit"] in ("1", "-") else f" {meta['unit']}"  # a count or a ratio has no unit to name
    if lo is not None and value < lo:
        raise ConfigError(f"{where}: expected a value >= {lo}{unit}, got {value}")
    if hi is not None and value > hi:
        raise ConfigError(f"{where}: expected a value <= {hi}{unit}, got {value}")
    return value


def build_config(data: dict[str, Any] | None = None, overrides: list[str] | None = None) -> Config:
    """Build a validated :class:`Config` from a TOML-shaped dict plus ``section.field=value`` overrides."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in (data or {}).items()}
    for item in overrides or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override {item!r}: expected section.field=value")
        key, value = item.split("=", 1)
        section, name = key.strip().split(".", 1)
        data.setdefault(section, {})
        if not isinstance(data[section], dict):
            raise ConfigError(f"[{section}]: expected a table")
        if section == "network":  # nested: network.eth.delay_ms=5, network.links.eth:0->1.loss=0.1
            table = data[section]
            *path, leaf = name.split(".") if not name.startswith("links.") else ["links", *name[6:].rsplit(".", 1)]
            for part in path:
                table = table.setdefault(part, {})
            table[leaf] = value.strip() if leaf != "seed" else _int_or_error(value.strip(), "network.seed")
        else:
            data[section][name] = value.strip()
    sections = {f.name: f for f in fields(Config)}
    built = {}
    for name, value in data.items():
        if name not in sections:
            raise ConfigError(f"unknown config section [{name}]; expected one of {', '.join(sections)}")
        if not isinstance(value, dict):
            raise ConfigError(f"[{name}]: expected a table of settings")
    for name, sf in sections.items():
        if name == "network":
            built[name] = NetworkConfig.parse(data.get(name))
            continue
        cls = sf.default_factory  # type: ignore[misc]
        given = data.get(name, {})
        known = {f.name: f for f in fields(cls)}
        for key in given:
            if key not in known:
                raise ConfigError(f"unknown setting {name}.{key}; expected one of {', '.join(known)}")
        built[name] = cls(**{k: _coerce(name, known[k], v) for k, v in given.items()})
    cfg = Config(**built)
    _check_consistency(cfg)
    return cfg


def _int_or_error(text: str, where: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"{where}: expected an integer, got {text!r}") from None


def timing_of(cfg: Config) -> str:
    """The timing in force (``sim.timing``, with ``auto`` resolved: modelled if a link has a delay, jitter or loss)."""
    if cfg.sim.timing != "auto":
        return cfg.sim.timing
    net = cfg.network
    links = [net.wifi, net.eth, *net.links.values()]
    return "modelled" if any(x.delay_ms or x.jitter_ms or x.loss for x in links) else "ideal"


def fleet_modelled(cfg: Config) -> bool:
    """Whether a fleet run puts its messages and computation on the simulated time line: the simulated clock, the
    lab's fabric, and modelled timing in force (``auto`` with a delay, jitter or loss)."""
    return cfg.lab.clock == "simulated" and cfg.lab.network == "fabric" and timing_of(cfg) == "modelled"


def fleet_timing(cfg: Config) -> str:
    """A fleet run's timing, as its summary names it: ``modelled`` (:func:`fleet_modelled`), ``realtime`` (the
    real-time clock) or ``ideal`` (the simulated clock that waits for every answer)."""
    if cfg.lab.clock == "realtime":
        return "realtime"
    return "modelled" if fleet_modelled(cfg) else "ideal"


def _check_consistency(cfg: Config) -> None:
    v = cfg.vehicle
    if v.rear_axle_to_cg_m > v.wheelbase_m:
        raise ConfigError("vehicle.rear_axle_to_cg_m must not exceed vehicle.wheelbase_m")
    if v.min_speed_mps >= v.max_speed_mps:
        raise ConfigError("vehicle.min_speed_mps must be below vehicle.max_speed_mps")
    if cfg.scenario.reference_speed_mps > v.max_speed_mps:
        raise ConfigError("scenario.reference_speed_mps must not exceed vehicle.max_speed_mps")
    if cfg.coupling.radius_m > cfg.coupling.obstacle_radius_m:
        raise ConfigError("coupling.radius_m must not exceed coupling.obstacle_radius_m")
    plan_s = cfg.controller.horizon_steps * cfg.controller.dt_s
    if cfg.controller.variant == "committed" and cfg.sim.command_timeout_s < plan_s - 1e-9:
        raise ConfigError(f"sim.command_timeout_s ({cfg.sim.command_timeout_s:g} s) is shorter than the plans "
                          f"(controller.horizon_steps x dt_s = {plan_s:g} s): a vehicle whose commands stop would brake "
                          f"off the plan the others keep to; set it to at least {plan_s:g}")
    flags = cfg.controller.solver_jit_flags.split()
    if not flags or not all(re.fullmatch(r"-[A-Za-z0-9_=.,+-]+", f) for f in flags):
        raise ConfigError(f"controller.solver_jit_flags: expected compiler options such as '-O2' or '-O3 -march=native', "
                          f"got {cfg.controller.solver_jit_flags!r}")


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Parse a TOML file; raise ConfigError naming ``what`` (e.g. "config file") on any problem."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {p} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p} is not valid TOML: {exc}") from None


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a TOML config file (optional) and apply overrides; raise ConfigError on any problem."""
    data = read_toml(path, "config file") if path is not None else {}
    return build_config(data, overrides)


def describe() -> str:
    """Every setting with its default, unit and meaning, as a TOML document of comments."""
    lines = ["# SCDMPC fleet configuration: every setting, its default and unit."]
    for sf in fields(Config):
        if sf.name == "network":
            lines.append(NETWORK_DOC)
            continue
        cls = sf.default_factory  # type: ignore[misc]
        lines.append(f"\n[{sf.name}]  # {cls.__doc__.strip().splitlines()[0]}")
        for f in fields(cls):
            default = f.default
            if isinstance(default, tuple):
                text = "[" + ", ".join(repr(x) for x in default) + "]"
            elif isinstance(default, bool):
                text = "true" if default else "false"
            elif isinstance(default, str):
                text = f'"{default}"'
            else:
                text = repr(default)
            lines.append(f"{f.name} = {text}  # [{f.metadata['unit']}] {f.metadata['doc']}")
    return "\n".join(lines) + "\n"


NETWORK_DOC = """
[network]  # emulated links (lab simulator): delay [ms] mean, jitter [ms] std. dev., loss probability
seed = 0  # random seed of the link emulation
wifi = { delay_ms = 0.0, jitter_ms = 0.0, loss = 0.0 }  # every vehicle <-> compute node link, both ways
eth = { delay_ms = 0.0, jitter_ms = 0.0, loss = 0.0 }  # every compute node -> compute node link

[network.links]  # per-link overrides, e.g. "eth:0->1" = { delay_ms = 50.0 } or "wifi:2" = { loss = 0.1 }"""
