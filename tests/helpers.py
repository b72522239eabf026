"""Small pieces several test modules share."""
import socket

# A grid sweep small enough for a test (6 scenes, a 2 x 2 grid, 3 runs, 300 MH steps) that still runs
# every stage: stimuli, vision, both IPEs under both force readings.
TINY_GRID = ["stimuli.n_test=6", "stimuli.datasets=[test]", "render.image_size=64", "render.view_size=64",
             "grid.sigma=[0,0.1]", "grid.phi=[0,40]", "physics.n_runs=3", "physics.force_scale=350",
             "physics.scenes_per_task=2", "vision.steps=300", "vision.burn_in=150", "vision.anneal_steps=100",
             "vision.thin=10", "vision.scenes_per_task=3"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
