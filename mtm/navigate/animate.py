"""An animated GIF of one episode: the humans, the robot and its path, its goal, and the predicted futures as
fading tracks (the near future strong, the far future faint). Needs matplotlib (extra ``plot``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unihumotion.errors import UnihumotionError

from ..outputs import check_writable, write_atomic
from .evaluate import EpisodeResult
from .scenario import RADIUS, Episode

HUMAN_COLOUR, ROBOT_COLOUR, GOAL_COLOUR = "tab:blue", "tab:red", "tab:green"


def write_gif(path: str | Path, episode: Episode, result: EpisodeResult, predictor_name: str,
              fps: float = 8.0, dpi: int = 80) -> int:
    """Write the animation of ``result`` (run with ``keep=True``) to ``path`` atomically; returns the number of
    episode frames drawn (the robot's positions; the last one is held for a second)."""
    check_writable(path)
    if result.robot is None:
        raise ValueError("the episode was run without keep=True")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.animation import FuncAnimation, PillowWriter
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle
    except ImportError:
        raise UnihumotionError("--gif needs matplotlib: pip install 'unihumotion[plot]'") from None

    robot, steps = result.robot, len(result.robot)
    humans = episode.humans[:steps]
    lim = max(5.0, float(np.abs(humans).max()) + 0.5, float(np.abs(robot).max()) + 0.5)
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), aspect="equal", xlabel="x (m)", ylabel="y (m)")
    ax.plot(*episode.robot_goal, marker="*", color=GOAL_COLOUR, markersize=16, linestyle="none", label="goal")
    men = [ax.add_patch(Circle((0, 0), RADIUS, color=HUMAN_COLOUR, alpha=0.8)) for _ in range(humans.shape[1])]
    bot = ax.add_patch(Circle((0, 0), RADIUS, color=ROBOT_COLOUR, alpha=0.9))
    (trail,) = ax.plot([], [], color=ROBOT_COLOUR, linewidth=1, alpha=0.6)
    tracks = LineCollection([], linewidths=2)
    ax.add_collection(tracks)
    title = ax.set_title("")
    handles = [Circle((0, 0), 0.1, color=HUMAN_COLOUR), Circle((0, 0), 0.1, color=ROBOT_COLOUR), ax.lines[0]]
    labels = ["humans", "robot", "goal"]
    if any(p is not None for p in result.predictions):
        handles.append(plt.Line2D([], [], color=HUMAN_COLOUR, linewidth=2, alpha=0.5))
        labels.append(f"predicted ({predictor_name})")
    ax.legend(handles, labels, loc="upper right", fontsize=7)

    def draw(k: int):
        for c, p in zip(men, humans[k]):
            c.center = (float(p[0]), float(p[1]))
        bot.center = (float(robot[k][0]), float(robot[k][1]))
        trail.set_data(robot[: k + 1, 0], robot[: k + 1, 1])
        segs, colours = _predicted_segments(result.predictions[k] if k < len(result.predictions) else None,
                                            humans[k])
        tracks.set_segments(segs)
        tracks.set_color(colours)
        end = f" - {result.outcome}" if k == steps - 1 else ""
        title.set_text(f"{predictor_name}: episode {episode.index}, t = {k * episode.dt:.2f} s{end}")
        return [*men, bot, trail, tracks, title]

    frames = list(range(steps)) + [steps - 1] * int(fps)  # hold the last frame for a second
    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    try:
        write_atomic(path, lambda tmp: anim.save(tmp, writer=PillowWriter(fps=fps), dpi=dpi))
    finally:
        plt.close(fig)
    return steps


def _predicted_segments(pred: np.ndarray | None, now: np.ndarray) -> tuple[list[np.ndarray], list[tuple]]:
    """Each human's predicted track from where it is ``now`` as line segments, fading with the horizon."""
    segs, colours = [], []
    if pred is not None:
        for i, fut in enumerate(pred):
            pts = np.concatenate([now[i][None], fut])  # now, then the predicted positions
            pts = pts[np.isfinite(pts).all(1)]
            for j in range(len(pts) - 1):
                segs.append(pts[j:j + 2])
                colours.append((0.12, 0.47, 0.71, 0.85 * (1 - j / max(len(pts) - 1, 1)) + 0.05))
    return segs, colours
