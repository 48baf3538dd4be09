"""The world side: what makes data and judges the robot (imports vrlpap_jax, never the reverse).

    sim.world     terrain worlds, textures, camera renderer, lidar, odometry, the MJX Jackal
    sim.demos     the hidden-preference demonstrator and vectorised demo generation
    sim.eval      the one closed loop, safety operator, baselines, metrics, evaluation, report
    sim.commands  the world-side `vrlpap` subcommands (demos, plan, eval, bench)
    sim.config    SimConfig and the experiment config (robot config + sim + eval)

See docs/architecture.md.
"""
