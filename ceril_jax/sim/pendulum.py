"""Pendulum-v1 (gymnasium), sub-stepped: semi-implicit Euler at dt / N per sub-step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ceril_jax.sim import render as R
from ceril_jax.sim.base import SubsteppedEnv


@struct.dataclass
class PendulumParams:
    max_speed: float = 8.0
    max_torque: float = 2.0
    g: float = 10.0
    m: float = 1.0
    l: float = 1.0  # noqa: E741 (gymnasium's name for the length)


def angle_normalize(x):
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


class Pendulum(SubsteppedEnv):
    """Action: torque [1] in [-2, 2] (clipped). q = [theta, theta_dot]; mu = [cos, sin, theta_dot]."""

    name = "pendulum"
    dt = 0.05
    max_steps = 200
    discrete = False
    screen = (500, 500)
    params_cls = PendulumParams
    DISTURBANCE_TARGETS = {"torque": 1}  # an angular impulse: theta_dot (rad/s)

    def sample_initial(self, key, params):
        return jax.random.uniform(key, (2,), jnp.float32, jnp.array([-jnp.pi, -1.0]), jnp.array([jnp.pi, 1.0]))

    def prepare_action(self, action, params):
        u = jnp.asarray(action, jnp.float32).reshape(-1)[0]
        return jnp.clip(u, -params.max_torque, params.max_torque)

    def advance(self, q, u, params, fraction):
        th, thdot = q
        dt = self.dt * fraction
        acc = 3 * params.g / (2 * params.l) * jnp.sin(th) + 3.0 / (params.m * params.l**2) * u
        thdot = jnp.clip(thdot + acc * dt, -params.max_speed, params.max_speed)
        return jnp.stack([th + thdot * dt, thdot])

    def reward_rate(self, q, u, params):
        th, thdot = q
        return -(angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2)

    def is_terminal(self, q, params):
        return jnp.bool_(False)

    def physics_vector(self, q):
        return jnp.stack([jnp.cos(q[0]), jnp.sin(q[0]), q[1]])

    def q_from_physics(self, mu):
        return jnp.stack([jnp.arctan2(mu[..., 1], mu[..., 0]), mu[..., 2]], axis=-1)

    def action_limit(self) -> float:
        return float(self.params.max_torque)

    # gymnasium's PendulumEnv.render geometry (500 x 500 screen; the torque arrow,
    # an image asset, is not drawn).
    BOUND = 2.2

    def _geometry(self):
        scale = self.screen[0] / (self.BOUND * 2)
        return scale, self.screen[0] // 2, 1.0 * scale, 0.2 * scale

    def dynamic_layers(self, q, params, sx, sy, px):
        scale, offset, rod_len, rod_w = self._geometry()
        angle = q[0] + jnp.pi / 2
        cx, cy = jnp.cos(angle), jnp.sin(angle)
        rod = R.sdf_box(sx, sy, offset + cx * rod_len / 2, offset + cy * rod_len / 2, rod_len / 2, rod_w / 2, angle)
        tip = R.sdf_circle(sx, sy, offset + cx * rod_len, offset + cy * rod_len, float(int(rod_w / 2)))
        red = R.colour((204, 77, 77), self.viewport)
        return [(R.coverage(rod, px), red), (R.coverage(tip, px), red)]

    def foreground_layers(self, sx, sy, px):
        scale, offset, rod_len, rod_w = self._geometry()
        pivot = R.sdf_circle(sx, sy, offset, offset, float(int(rod_w / 2)))
        axle = R.sdf_circle(sx, sy, offset, offset, float(int(0.05 * scale)))
        return [
            (R.coverage(pivot, px), R.colour((204, 77, 77), self.viewport)),
            (R.coverage(axle, px), R.colour((0, 0, 0), self.viewport)),
        ]
