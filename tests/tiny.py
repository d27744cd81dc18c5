"""The small CartPole run that the trainer and CLI tests build on, as `key=value`
arguments: 36 x 36 frames, 2 sub-steps, 4 envs x 8 decisions, a 4-8-8 encoder, one PPO
epoch, an evaluation of 2 episodes after every update. Tests add their own keys after
it (a later key wins)."""

TINY = [
    "env=cartpole",
    "sim.height=36",
    "sim.width=36",
    "sim.substeps=2",
    "ppo.num_envs=4",
    "ppo.num_steps=8",
    "ppo.minibatch_size=16",
    "ppo.epochs=1",
    "updates_per_chunk=1",
    "eval_every=1",
    "total_steps=64",
    "eval_episodes=2",
    "net.channels=[4,8,8]",
    "net.features=16",
    "net.hidden=[16,16]",
    "tb_video_decisions=0",
]
