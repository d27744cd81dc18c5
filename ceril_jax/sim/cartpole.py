"""CartPole-v1 (gymnasium), sub-stepped: Euler integration at tau / N per sub-step."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from ceril_jax.sim import render as R
from ceril_jax.sim.base import SubsteppedEnv


@struct.dataclass
class CartPoleParams:
    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5  # half the pole's length
    force_mag: float = 10.0
    x_threshold: float = 2.4
    theta_threshold: float = 12 * 2 * math.pi / 360


class CartPole(SubsteppedEnv):
    """Actions: 0 pushes left, 1 pushes right. q = mu = [x, x_dot, theta, theta_dot]."""

    name = "cartpole"
    dt = 0.02
    max_steps = 500
    discrete = True
    num_actions = 2
    screen = (600, 400)
    params_cls = CartPoleParams
    DISTURBANCE_TARGETS = {"pole": 3, "cart": 1}  # theta_dot (rad/s), x_dot (m/s)

    def sample_initial(self, key, params):
        return jax.random.uniform(key, (4,), jnp.float32, -0.05, 0.05)

    def prepare_action(self, action, params):
        return jnp.asarray(action).astype(jnp.int32).reshape(())

    def advance(self, q, action, params, fraction):
        x, x_dot, theta, theta_dot = q
        total_mass = params.masspole + params.masscart
        polemass_length = params.masspole * params.length
        force = jnp.where(action == 1, params.force_mag, -params.force_mag)
        cos, sin = jnp.cos(theta), jnp.sin(theta)
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        thetaacc = (params.gravity * sin - cos * temp) / (
            params.length * (4.0 / 3.0 - params.masspole * cos**2 / total_mass)
        )
        xacc = temp - polemass_length * thetaacc * cos / total_mass
        tau = self.dt * fraction
        return jnp.stack([x + tau * x_dot, x_dot + tau * xacc, theta + tau * theta_dot, theta_dot + tau * thetaacc])

    def reward_rate(self, q, action, params):
        return jnp.float32(1.0)

    def is_terminal(self, q, params):
        x, theta = q[0], q[2]
        return (jnp.abs(x) > params.x_threshold) | (jnp.abs(theta) > params.theta_threshold)

    def physics_vector(self, q):
        return q

    # gymnasium's CartPoleEnv.render geometry, in its 600 x 400 screen units.
    CART_Y, CART_W, CART_H, POLE_W = 100.0, 50.0, 30.0, 10.0

    def dynamic_layers(self, q, params, sx, sy, px):
        vp = self.viewport
        scale = self.screen[0] / (2 * params.x_threshold)
        cart_x = q[0] * scale + self.screen[0] / 2.0
        theta = q[2]
        pole_len = scale * 2 * params.length
        axle_y = self.CART_Y + self.CART_H / 4.0
        # The pole spans [-w/2, len - w/2] along its axis from the axle, turned by -theta.
        along = (pole_len - self.POLE_W) / 2.0
        pole = R.sdf_box(
            sx,
            sy,
            cart_x + jnp.sin(theta) * along,
            axle_y + jnp.cos(theta) * along,
            self.POLE_W / 2,
            pole_len / 2,
            -theta,
        )
        cart = R.sdf_box(sx, sy, cart_x, self.CART_Y, self.CART_W / 2, self.CART_H / 2)
        axle = R.sdf_circle(sx, sy, cart_x, axle_y, float(int(self.POLE_W / 2)))
        return [
            (R.coverage(cart, px), R.colour((0, 0, 0), vp)),
            (R.coverage(pole, px), R.colour((202, 152, 101), vp)),
            (R.coverage(axle, px), R.colour((129, 132, 203), vp)),
        ]

    def foreground_layers(self, sx, sy, px):
        # The track is drawn last, over the cart: a static line one pixel thick at least.
        track = jnp.abs(sy - self.CART_Y) - max(0.5, px / 2) + 0.0 * sx
        return [(R.coverage(track, px), R.colour((0, 0, 0), self.viewport))]
