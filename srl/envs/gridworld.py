"""`gridworld/<N>`: an N×N grid drawn with numpy (no GL); the agent is visible, the goal is not."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from srl.config import RenderConfig, TaskConfig
from srl.envs.base import PixelEnv

Cell = tuple[int, int]  # (row, col), row 0 at the top
MOVES = {"stay": (0, 0), "up": (-1, 0), "down": (1, 0), "left": (0, -1), "right": (0, 1)}
BACKGROUND, LINE, AGENT = (30, 30, 30), (90, 90, 90), (240, 200, 40)


def action_to_move(action: np.ndarray, dead_zone: float = 0.3) -> str:
    """The larger |component| picks the move: a[0] right(+)/left(-), a[1] up(+)/down(-); stay if both < dead_zone."""
    x, y = float(action[0]), float(action[1])
    if max(abs(x), abs(y)) < dead_zone:
        return "stay"
    if abs(x) >= abs(y):
        return "right" if x > 0 else "left"
    return "up" if y > 0 else "down"


class GridWorld(PixelEnv):
    """Reward 1 on reaching the goal, else -step_penalty; the goal is drawn from `goals` at each reset."""

    def __init__(self, size: int, episode_steps: int, image_size: int = 84, goals: Sequence[Cell] | None = None,
                 start: Cell = (0, 0), step_penalty: float = 0.0, terminate_on_goal: bool = True,
                 dead_zone: float = 0.3, seed: int | None = None, action_repeat: int = 1) -> None:
        """episode_steps counts moves (simulator steps): an agent step repeats its move action_repeat times."""
        self.size = size
        self.start = tuple(start)
        self.goals = [tuple(g) for g in goals] if goals is not None else [
            (r, c) for r in range(size) for c in range(size) if (r, c) != self.start]
        self.step_penalty = step_penalty
        self.terminate_on_goal = terminate_on_goal
        self.dead_zone = dead_zone
        self.goal: Cell = self.goals[0]
        self._fixed_goal: Cell | None = None
        self.pos: Cell = self.start
        self._edges = np.linspace(0, image_size, size + 1).round().astype(int)
        self._background = self._draw_background(image_size)
        self._canvas = self._background.copy()
        self._drawn: Cell | None = None
        super().__init__(2, image_size, action_repeat, episode_steps, seed)

    def _draw_background(self, image_size: int) -> np.ndarray:
        image = np.empty((image_size, image_size, 3), np.uint8)
        image[:] = BACKGROUND
        for edge in self._edges[1:-1]:
            image[edge, :] = LINE
            image[:, edge] = LINE
        return image

    def _cell(self, cell: Sequence[int]) -> Cell:
        cell = (int(cell[0]), int(cell[1]))
        if not (0 <= cell[0] < self.size and 0 <= cell[1] < self.size):
            raise ValueError(f"goal {cell} is outside the {self.size}x{self.size} grid")
        return cell

    def set_task(self, params: dict) -> None:
        """A srl.tasks.GridGoals task: {"goal": (row, col)}, fixed from the next reset() on (every later episode)."""
        if set(params) != {"goal"}:
            raise ValueError(f"gridworld task parameters are {{'goal': (row, col)}}, got keys {sorted(params)}")
        self._fixed_goal = self._cell(params["goal"])  # self.goal (this episode's) changes at reset

    def _reset_sim(self, seed: int | None) -> None:
        if self._fixed_goal is None:
            self.goal = self.goals[int(self.np_random.integers(len(self.goals)))]
        else:
            self.goal = self._fixed_goal
        self.pos = self.start

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        dr, dc = MOVES[action_to_move(action, self.dead_zone)]
        self.pos = (min(max(self.pos[0] + dr, 0), self.size - 1), min(max(self.pos[1] + dc, 0), self.size - 1))
        at_goal = self.pos == self.goal
        reward = 1.0 if at_goal else -self.step_penalty
        return reward, at_goal and self.terminate_on_goal, at_goal, 1.0

    def state(self) -> np.ndarray:
        """The agent's (row, col) / (size − 1): LDM's gridworld state. The goal is not in it."""
        return np.array(self.pos, np.float32) / (self.size - 1)

    def _render(self) -> np.ndarray:
        # Only the agent square changes: restore the background under the old one, draw the new one.
        if self._drawn != self.pos:
            if self._drawn is not None:
                box = self._box(self._drawn)
                self._canvas[box] = self._background[box]
            self._canvas[self._box(self.pos)] = AGENT
            self._drawn = self.pos
        return self._canvas

    def _box(self, cell: Cell) -> tuple[slice, slice]:
        (r, c), e = cell, self._edges
        return slice(e[r] + 2, e[r + 1] - 1), slice(e[c] + 2, e[c + 1] - 1)

    def _free(self) -> None:
        pass


def make(task: TaskConfig, render: RenderConfig, seed: int) -> PixelEnv:
    """reward_mode sparse: 1 at the goal, which ends the episode. varibad: −0.1 per step off the goal and 1 per
    step on it, never ending early (VariBAD's gridworld, where returning to a found goal is what pays)."""
    varibad = task.reward_mode == "varibad"
    return GridWorld(int(task.name.split("/", 1)[1]), task.episode_frames, task.image_size, seed=seed,
                     step_penalty=0.1 if varibad else 0.0, terminate_on_goal=not varibad,
                     action_repeat=task.action_repeat)
