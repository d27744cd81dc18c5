"""MountainCar-v0 (gymnasium), sub-stepped.

gymnasium's MountainCar has no dt: one gymnasium step is one time unit, and a sub-step
adds 1/N of the velocity increment and then 1/N of the velocity to the position.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ceril_jax.sim import render as R
from ceril_jax.sim.base import SubsteppedEnv


@struct.dataclass
class MountainCarParams:
    min_position: float = -1.2
    max_position: float = 0.6
    max_speed: float = 0.07
    goal_position: float = 0.5
    goal_velocity: float = 0.0
    force: float = 0.001
    gravity: float = 0.0025


def height(xs):
    return np.sin(3 * xs) * 0.45 + 0.55


class MountainCar(SubsteppedEnv):
    """Actions: 0 push left, 1 no push, 2 push right. q = mu = [position, velocity]."""

    name = "mountaincar"
    dt = 1.0
    max_steps = 200
    discrete = True
    num_actions = 3
    screen = (600, 400)
    params_cls = MountainCarParams
    DISTURBANCE_TARGETS = {"velocity": 1}

    def sample_initial(self, key, params):
        return jnp.stack([jax.random.uniform(key, (), jnp.float32, -0.6, -0.4), jnp.float32(0.0)])

    def prepare_action(self, action, params):
        return jnp.asarray(action).astype(jnp.int32).reshape(())

    def advance(self, q, action, params, fraction):
        position, velocity = q
        accel = (action - 1) * params.force + jnp.cos(3 * position) * (-params.gravity)
        velocity = jnp.clip(velocity + accel * fraction, -params.max_speed, params.max_speed)
        position = jnp.clip(position + velocity * fraction, params.min_position, params.max_position)
        velocity = jnp.where((position == params.min_position) & (velocity < 0), 0.0, velocity)
        return jnp.stack([position, velocity])

    def reward_rate(self, q, action, params):
        return jnp.float32(-1.0)

    def is_terminal(self, q, params):
        return (q[0] >= params.goal_position) & (q[1] >= params.goal_velocity)

    def physics_vector(self, q):
        return q

    # gymnasium's MountainCarEnv.render geometry, in its 600 x 400 screen units.
    CAR_W, CAR_H, CLEARANCE = 40.0, 20.0, 10.0

    @property
    def _scale(self):
        p = self.params
        return self.screen[0] / (p.max_position - p.min_position)

    def background_layers(self, sx, sy, px):
        p = self.params
        xs = np.linspace(p.min_position, p.max_position, 100)
        points = np.stack([(xs - p.min_position) * self._scale, height(xs) * self._scale], axis=1)
        hill = R.sdf_polyline(sx, sy, points, max(0.5, px / 2))
        return [(R.coverage(hill, px), R.colour((0, 0, 0), self.viewport))]

    def dynamic_layers(self, q, params, sx, sy, px):
        pos = q[0]
        angle = jnp.cos(3 * pos)
        c, s = jnp.cos(angle), jnp.sin(angle)
        x0 = (pos - params.min_position) * self._scale
        y0 = self.CLEARANCE + (jnp.sin(3 * pos) * 0.45 + 0.55) * self._scale
        # The body spans [-w/2, w/2] x [0, h] in the car's frame, turned by `angle`.
        half_h = self.CAR_H / 2
        body = R.sdf_box(sx, sy, x0 - s * half_h, y0 + c * half_h, self.CAR_W / 2, half_h, angle)
        layers = [(R.coverage(body, px), R.colour((0, 0, 0), self.viewport))]
        for side in (1.0, -1.0):
            off = side * self.CAR_W / 4
            wheel = R.sdf_circle(sx, sy, x0 + c * off, y0 + s * off, float(int(self.CAR_H / 2.5)))
            layers.append((R.coverage(wheel, px), R.colour((128, 128, 128), self.viewport)))
        return layers

    def foreground_layers(self, sx, sy, px):
        p = self.params
        flag_x = int((p.goal_position - p.min_position) * self._scale)
        flag_y1 = int(height(p.goal_position) * self._scale)
        flag_y2 = flag_y1 + 50
        pole = R.sdf_segment(sx, sy, flag_x, flag_y1, flag_x, flag_y2, max(0.5, px / 2))
        flag = R.sdf_convex_polygon(
            sx, sy, np.array([(flag_x, flag_y2), (flag_x, flag_y2 - 10), (flag_x + 25, flag_y2 - 5)])
        )
        return [
            (R.coverage(pole, px), R.colour((0, 0, 0), self.viewport)),
            (R.coverage(flag, px), R.colour((204, 204, 0), self.viewport)),
        ]
