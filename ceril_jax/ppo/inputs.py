"""What each kind of model input is, in one place: how the env is built for it, what the
model sees of an observation, the dtype the rollout stores it in, and the frames an
episode's film shows. One object per kind of `ceril_jax.registry.INPUTS`:

- `state`: mu itself (`model=state`);
- `rgb`: the decision's latest RGB frame (`naturecnn`);
- `volume`: the event count volume [N, H, W, 2], a bin per sub-step (`ceril`, `snn`);
- `event_frame`: the volume summed over the decision, [H, W, 2] (`naturecnn_e`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ceril_jax import events as ev
from ceril_jax import sim
from ceril_jax.registry import EVENT_INPUTS, INPUTS


class InputKind:
    """The defaults: a frame env seen as it is (subclasses say what differs)."""

    name = ""
    sim_options: dict = {}  # what `sim.make` is asked for besides the run's options
    reads_events = False  # an event camera on top of the frames
    has_estimate = True  # a projection head estimates mu (model=state reads mu)

    def make_env(self, env: str, options: dict, camera: ev.EventConfig) -> tuple:
        """(the simulated env, the env stack the model reads from)."""
        base = sim.make(env, **options, **self.sim_options)
        return base, base

    def view(self, obs):
        """The model's input from one env's observation."""
        return obs

    def storage_dtype(self, camera: ev.EventConfig, substeps: int):
        """The dtype the rollout stores the inputs in (None: as computed)."""
        return None

    def film_frames(self, base, state):
        """The N frames of one env's decision for a film: kept by the env (a host env's
        frames cannot be re-rendered), or re-rendered from mu (pure-JAX envs)."""
        if "frames" in state.info:
            return state.info["frames"]
        if base.host_backed:
            raise ValueError(
                f"no frames to film for model input {self.name!r} on host env {base.name!r}: use video=false"
            )
        return jax.vmap(base.render)(base.q_from_physics(state.info["frame_physics"]))


class State(InputKind):
    name = "state"
    sim_options = {"obs": "state"}
    has_estimate = False


class Rgb(InputKind):
    name = "rgb"
    sim_options = {"rgb": True}

    def view(self, obs):
        return obs[-1]

    def film_frames(self, base, state):
        return state.obs


class Volume(InputKind):
    name = "volume"
    reads_events = True
    bins = 1  # sub-steps summed in one stored count

    def make_env(self, env, options, camera):
        base = sim.make(env, **options)
        # A host env's frames cannot be re-rendered from mu later: keep them (films).
        return base, ev.wrap(base, camera, keep_frames=base.host_backed)

    def storage_dtype(self, camera, substeps):
        """Event counts are small integers: uint8 or uint16 where no stored count can
        exceed it (exactly; a quarter or half of float32's bytes to store and gather)."""
        bound = ev.max_count(camera)
        if bound is None:  # noise that leaves the counts unbounded
            return None
        bins = substeps if self.bins is None else self.bins
        return next((d for d in (jnp.uint8, jnp.uint16) if bound * bins <= jnp.iinfo(d).max), None)


class EventFrame(Volume):
    name = "event_frame"
    bins = None  # the whole decision's sub-steps

    def view(self, obs):
        return ev.event_frame(obs)


INPUT_KINDS: dict[str, InputKind] = {kind.name: kind for kind in (State(), Rgb(), Volume(), EventFrame())}
assert set(INPUT_KINDS) == set(INPUTS), "one input kind per registry.INPUTS"
assert {k for k, kind in INPUT_KINDS.items() if kind.reads_events} == set(EVENT_INPUTS)
