"""CrowdNav scenarios (circle and square crossing), the humans simulated by JuPedSim.

As CrowdNav's standard test (Chen et al. 2019, ``crowd_sim.py``): humans of radius 0.3 m and preferred speed
1 m/s start on a circle of radius 4 m, each position perturbed by up to +-0.5 m in x and y, and walk to the
opposite point; or, square crossing, start on one side of a 10 m square and walk to a random point on the other
side. A start closer than 0.2 m (the discomfort distance) beyond contact to another agent's start or goal (the
robot's included) is drawn again. The robot goes from (0, -4) to (0, 4). It is invisible to the humans, so their
motion does not depend on the robot at all: an episode's human trajectories are simulated once, up front, and
every navigator (and the oracle) sees the same ones.

The humans are JuPedSim agents (``jupedsim``, optional extra ``nav``): the collision-free speed model (Tordeux
et al. 2016; velocity based like CrowdNav's ORCA, the default here) or JuPedSim's social force model. Each walks
to a waiting point at its goal and stands there. JuPedSim integrates at 0.01 s; positions are recorded every
control step (0.25 s). An episode is a pure function of (seed, index, scenario): no global random state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from unihumotion.errors import UnihumotionError

DT = 0.25  # control and record step, s
TIME_LIMIT = 25.0  # s
RADIUS = 0.3  # humans and robot, m
V_PREF = 1.0  # m/s
DISCOMFORT = 0.2  # m beyond contact
CIRCLE_RADIUS = 4.0
SQUARE_WIDTH = 10.0
ROBOT_START = (0.0, -4.0)
ROBOT_GOAL = (0.0, 4.0)
INNER_DT = 0.01  # JuPedSim's integration step (its recommended default)
KINDS = ("circle", "square")
HUMAN_MODELS = ("cfsm", "sfm")
MIN_HUMANS, MAX_HUMANS = 1, 20
MAX_DRAWS = 100_000


def require_jupedsim():
    """The ``jupedsim`` module, or the one-line error saying how to install it."""
    try:
        import jupedsim
    except ImportError:
        raise UnihumotionError("the crowd simulator needs jupedsim: pip install 'unihumotion[nav]' (or pip install "
                               "jupedsim)") from None
    return jupedsim


@dataclass(frozen=True)
class Scenario:
    """What an episode looks like: crossing kind, number of humans, their model, time limit and step."""

    kind: str = "circle"
    humans: int = 5
    human_model: str = "cfsm"
    time_limit: float = TIME_LIMIT
    dt: float = DT

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise UnihumotionError(f"unknown scenario {self.kind!r}; known: {', '.join(KINDS)}")
        if self.human_model not in HUMAN_MODELS:
            raise UnihumotionError(f"unknown human model {self.human_model!r}; known: {', '.join(HUMAN_MODELS)}")
        if not (isinstance(self.humans, int) and MIN_HUMANS <= self.humans <= MAX_HUMANS):
            raise UnihumotionError(f"humans must be {MIN_HUMANS} to {MAX_HUMANS}, got {self.humans!r}")
        if not (0 < self.dt <= 1 and 0 < self.time_limit <= 3600):
            raise UnihumotionError("the step must be in (0, 1] s and the time limit in (0, 3600] s")

    @property
    def steps(self) -> int:
        """Control steps within the time limit."""
        return int(round(self.time_limit / self.dt))


@dataclass
class Episode:
    """One episode: the robot's start and goal, the humans' starts and goals, and their positions (T, N, 2) at
    t = 0, dt, 2 dt, ... up to the time limit plus ``extra`` seconds (the oracle's horizon)."""

    seed: int
    index: int
    scenario: Scenario
    robot_start: np.ndarray  # (2,)
    robot_goal: np.ndarray  # (2,)
    starts: np.ndarray  # (N, 2)
    goals: np.ndarray  # (N, 2)
    humans: np.ndarray  # (T, N, 2)

    @property
    def dt(self) -> float:
        return self.scenario.dt


def episode_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of episode ``index`` of a run with ``seed`` (independent streams per episode)."""
    return np.random.default_rng([int(seed), int(index)])


def _far_enough(p: np.ndarray, others: list[np.ndarray]) -> bool:
    min_dist = 2 * RADIUS + DISCOMFORT
    return all(float(np.hypot(*(p - o))) >= min_dist for o in others)


def sample_humans(rng: np.random.Generator, scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (N, 2) drawn as CrowdNav's ``generate_circle_crossing_human`` /
    ``generate_square_crossing_human`` draw them (the same rejection rules)."""
    robot = [np.array(ROBOT_START), np.array(ROBOT_GOAL)]
    starts: list[np.ndarray] = []
    goals: list[np.ndarray] = []
    for _ in range(scenario.humans):
        if scenario.kind == "square":
            sign = -1.0 if rng.random() > 0.5 else 1.0
        for _ in range(MAX_DRAWS):
            if scenario.kind == "circle":
                angle = rng.random() * 2 * math.pi
                noise = (rng.random(2) - 0.5) * V_PREF
                p = np.array([CIRCLE_RADIUS * math.cos(angle), CIRCLE_RADIUS * math.sin(angle)]) + noise
                if _far_enough(p, robot + starts + goals):  # start vs every start and goal (goal = -start)
                    g = -p
                    break
            else:
                p = np.array([rng.random() * SQUARE_WIDTH * 0.5 * sign, (rng.random() - 0.5) * SQUARE_WIDTH])
                if _far_enough(p, robot[:1] + starts):  # CrowdNav checks the starts only here
                    g = np.array([rng.random() * SQUARE_WIDTH * 0.5 * -sign, (rng.random() - 0.5) * SQUARE_WIDTH])
                    break
        else:
            raise UnihumotionError(f"could not place {scenario.humans} humans in the {scenario.kind} scenario")
        starts.append(p)
        goals.append(g)
    return np.array(starts, float).reshape(-1, 2), np.array(goals, float).reshape(-1, 2)


def simulate_humans(starts: np.ndarray, goals: np.ndarray, scenario: Scenario, seconds: float) -> np.ndarray:
    """Positions (T, N, 2) every ``scenario.dt`` from 0 to ``seconds`` (inclusive, rounded up to a step), as
    JuPedSim moves them: each human walks to a waiting point at its goal and stays there."""
    jps = require_jupedsim()
    import shapely

    half = 3 * max(CIRCLE_RADIUS, SQUARE_WIDTH)
    area = shapely.Polygon([(-half, -half), (half, -half), (half, half), (-half, half)])
    if scenario.human_model == "cfsm":
        model = jps.CollisionFreeSpeedModel()
    else:
        model = jps.SocialForceModel()
    sim = jps.Simulation(model=model, geometry=area, dt=INNER_DT)
    ids = []
    for s, g in zip(starts, goals):
        stage = sim.add_waiting_set_stage([(float(g[0]), float(g[1]))])
        journey = sim.add_journey(jps.JourneyDescription([stage]))
        pos = (float(s[0]), float(s[1]))
        if scenario.human_model == "cfsm":
            params = jps.CollisionFreeSpeedModelAgentParameters(
                position=pos, desired_speed=V_PREF, radius=RADIUS, time_gap=1.0, journey_id=journey, stage_id=stage)
        else:
            heading = (g - s) / max(float(np.hypot(*(g - s))), 1e-9)
            params = jps.SocialForceModelAgentParameters(
                position=pos, orientation=(float(heading[0]), float(heading[1])), desired_speed=V_PREF,
                radius=RADIUS, journey_id=journey, stage_id=stage)
        ids.append(sim.add_agent(params))
    inner = int(round(scenario.dt / INNER_DT))
    frames = int(math.ceil(seconds / scenario.dt - 1e-9)) + 1
    out = np.empty((frames, len(ids), 2))
    for t in range(frames):
        if t:
            sim.iterate(inner)
        for j, aid in enumerate(ids):
            out[t, j] = sim.agent(aid).position
    return out


def make_episode(seed: int, index: int, scenario: Scenario, extra_seconds: float = 5.0) -> Episode:
    """Episode ``index`` of the run with ``seed``; the humans are simulated ``extra_seconds`` past the time limit
    so that the oracle knows their future over its whole horizon at the last step."""
    starts, goals = sample_humans(episode_rng(seed, index), scenario)
    humans = simulate_humans(starts, goals, scenario, scenario.time_limit + max(extra_seconds, 0.0))
    return Episode(int(seed), int(index), scenario, np.array(ROBOT_START, float), np.array(ROBOT_GOAL, float),
                   starts, goals, humans)
