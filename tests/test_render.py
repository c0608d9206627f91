"""Rollouts, frames and videos for CartPole, Pong and Hopper; clear errors
when ffmpeg or OpenGL is missing."""

from __future__ import annotations

import types

import mediapy
import numpy as np
import pytest

from rlteach import headless, render
from rlteach.errors import RLTeachError
from tests.test_plots import dqn_runs  # noqa: F401  (a shared fixture)

PONG = "PongNoFrameskip-v4"


def _not_all_alike(video: np.ndarray) -> bool:
    video = video.astype(np.float64)
    return float(np.abs(video - video[0]).max(axis=(1, 2, 3)).max()) > 30


def _read(path) -> np.ndarray:
    return np.asarray(mediapy.read_video(str(path)))


def test_cartpole_video_round_trip(tmp_path):
    ro = render.rollout("random", "CartPole-v1", max_steps=12, progress=False)
    t = len(ro)
    assert 1 <= t <= 12 and ro.frames.shape == (t, 400, 600, 3)
    assert ro.frames.dtype == np.uint8
    assert ro.fps == 50 and ro.action.shape == (t,)
    assert ro.q_values is None and ro.alpha is None
    out = render.write_video(ro, tmp_path / "cartpole.mp4")
    video = _read(out)
    assert video.shape == (t, 400, 600, 3)
    assert _not_all_alike(video)
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_cartpole_cli_streams_a_video(tmp_path, capsys):
    out = tmp_path / "sub" / "c.mp4"
    argv = ["random", "--env", "CartPole-v1", "--episodes", "2"]
    argv += ["--max-steps", "8", "--out", str(out), "--quiet", "--seed", "3"]
    assert render.main(argv) == 0
    same = render.rollout(
        "random",
        "CartPole-v1",
        episodes=2,
        max_steps=8,
        seed=3,
        progress=False,
    )
    video = _read(out)
    assert video.shape == (len(same), 400, 600, 3)
    np.testing.assert_array_equal(same.lengths, [8, 8])
    assert f"{len(same)} frames" in capsys.readouterr().out


def test_cli_random_needs_env(tmp_path):
    with pytest.raises(RLTeachError, match="--env"):
        render.main(["random", "--out", str(tmp_path / "v.mp4")])


def test_pong_video_round_trip(tmp_path):
    ro = render.rollout("random", PONG, max_steps=24, progress=False)
    assert ro.frames.shape == (24, 210, 160, 3)
    assert ro.fps == 15.0  # 60 Hz console, the agent acts every 4th frame
    out = render.write_video(ro.frames, tmp_path / "pong.mp4", fps=ro.fps)
    video = _read(out)
    assert video.shape == (24, 210, 160, 3)
    assert _not_all_alike(video)


def test_pong_side_by_side_shows_the_agents_stack():
    seen = []

    def policy(obs):
        seen.append(np.array(obs))
        return 0

    ro = render.rollout(
        policy, PONG, max_steps=6, side_by_side=True, progress=False
    )
    assert ro.frames.shape == (6, 210, 210 + 160, 3)
    game, stack = ro.frames[:, :, :160], ro.frames[:, :, 160:]
    assert (stack[..., 0] == stack[..., 1]).all()  # greyscale
    assert not (game[..., 0] == game[..., 1]).all()  # colour
    assert seen[0].shape == (4, 84, 84)
    np.testing.assert_array_equal(stack[3], render.tile_stack(seen[3], 210))


def test_tile_stack_layout():
    stack = np.stack(
        [np.full((84, 84), v, np.uint8) for v in (10, 20, 30, 40)]
    )
    img = render.tile_stack(stack, 168)
    assert img.shape == (168, 168, 3) and img.dtype == np.uint8
    # oldest top left, newest bottom right (away from the dark lines)
    assert img[40, 40, 0] == 10 and img[40, 120, 0] == 20
    assert img[120, 40, 0] == 30 and img[120, 120, 0] == 40
    with pytest.raises(RLTeachError, match="4 stacked frames"):
        render.tile_stack(np.zeros((4, 3)), 10)


def test_resize_nearest_matches_a_loop():
    img = np.arange(6 * 4).reshape(6, 4)
    out = render._resize_nearest(img, 9, 3)
    naive = [[img[i * 6 // 9, j * 4 // 3] for j in range(3)] for i in range(9)]
    np.testing.assert_array_equal(out, naive)


def test_draw_cartpole_follows_the_state():
    env = types.SimpleNamespace(
        x_threshold=2.4, length=0.5, state=(0.0, 0.0, 0.0, 0.0)
    )
    upright = render.draw_cartpole(env)
    assert upright.shape == (400, 600, 3)
    pole = (upright == (202, 152, 101)).all(-1)
    cols = np.nonzero(pole.any(0))[0]
    assert abs(cols.mean() - 300) < 1  # vertical, above the cart's centre
    env.state = (1.0, 0.0, 0.3, 0.0)
    moved = render.draw_cartpole(env)
    cart = (moved == 0).all(-1)[290]  # a row through the cart
    assert abs(np.nonzero(cart)[0].mean() - (300 + 125)) < 1
    tilted = (moved == (202, 152, 101)).all(-1)
    top = np.nonzero(tilted.any(1))[0].min()
    assert np.nonzero(tilted[top])[0].mean() > 425  # leans right


def test_draw_pendulum_follows_the_state_and_the_torque():
    env = types.SimpleNamespace(state=(0.0, 0.0), last_u=None, max_torque=2.0)
    red = (204, 77, 77)
    upright = render.draw_pendulum(env, size=200)
    assert upright.shape == (200, 200, 3)
    rod = (upright == red).all(-1)
    rows, cols = np.nonzero(rod)
    # above the pivot (the rod is 8 px thick, round at its ends)
    assert rows.max() <= 108 and rows.min() < 30
    assert abs(cols.mean() - 100) < 1
    blue = (60, 110, 200)
    assert not (upright == blue).all(-1).any()  # no torque applied yet
    env.state, env.last_u = (np.pi / 2, 0.0), 1.0
    right = render.draw_pendulum(env, size=200)
    rows, cols = np.nonzero((right == red).all(-1))
    assert abs(rows.mean() - 100) < 1 and cols.min() >= 92  # points right
    assert cols.max() > 170
    bar = np.nonzero((right == blue).all(-1).any(0))[0]
    assert bar.min() == 100 and bar.max() == 140  # half the max torque


def test_pendulum_rollout_without_pygame():
    ro = render.rollout(
        "random", "Pendulum-v1", seed=0, max_steps=5, progress=False
    )
    assert ro.frames.shape == (5, 500, 500, 3)
    assert ro.frames.dtype == np.uint8
    # each frame shows the rod, and the torque bar from the second on
    assert all((f == (204, 77, 77)).all(-1).sum() > 100 for f in ro.frames)
    assert not (ro.frames[0] == (60, 110, 200)).all(-1).any()
    assert (ro.frames[1] == (60, 110, 200)).all(-1).any()


@pytest.mark.parametrize("algo", ["sac", "ddpg", "td3"])
def test_continuous_agents_roll_out(algo):
    from rlteach.agents import ddpg, sac

    if algo == "sac":
        cfg = sac.make_config("pendulum", hidden=(8, 8))
        agent = sac.SACAgent(cfg, 3, 1, [-2.0], [2.0])
    else:
        cfg = ddpg.make_config("pendulum", algo=algo, hidden=(8, 8))
        agent = ddpg.DDPGAgent(cfg, 3, 1, [-2.0], [2.0])
    ro = render.rollout(agent, seed=1, max_steps=3, progress=False)
    assert ro.frames.shape == (3, 500, 500, 3)
    assert ro.q_values is None  # a critic needs an action: no Q row
    assert ro.action.shape == (3, 1) and np.abs(ro.action).max() <= 2.0


def test_hopper_video_round_trip(tmp_path):
    ro = render.rollout(
        "random",
        "Hopper-v5",
        max_steps=10,
        width=96,
        height=64,
        progress=False,
    )
    assert ro.frames.shape == (10, 64, 96, 3)
    assert ro.action.shape == (10, 3) and ro.fps == 125.0
    out = render.write_video(ro, tmp_path / "hopper.mp4")
    video = _read(out)
    assert video.shape == (10, 64, 96, 3)
    assert _not_all_alike(video)


def test_hopper_size_beyond_the_default_offscreen_buffer():
    ro = render.rollout(
        "random",
        "Hopper-v5",
        max_steps=2,
        width=700,
        height=64,
        progress=False,
    )
    assert ro.frames.shape == (2, 64, 700, 3)


class _FakeAgent:
    """An agent with the contract's attributes: act, q_values, alpha."""

    def __init__(self):
        self.cfg = types.SimpleNamespace(env_id="CartPole-v1")
        self.alpha = 0.25
        self.calls = []

    def act(self, obs, explore):
        self.calls.append(explore)
        return int(obs[2] > 0)

    def q_values(self, obs):
        return np.array([obs[0], obs[1]])


def test_agent_q_values_and_alpha_are_recorded():
    agent = _FakeAgent()
    ro = render.rollout(
        agent, max_steps=5, width=60, height=40, progress=False
    )
    assert ro.env_id == "CartPole-v1" and ro.frames.shape == (5, 40, 60, 3)
    assert ro.q_values.shape == (5, 2)
    np.testing.assert_array_equal(ro.alpha, 0.25)
    assert agent.calls == [False] * 5  # greedy


def test_render_a_trained_run(dqn_runs, tmp_path):  # noqa: F811
    ro = render.rollout(dqn_runs[0], max_steps=5, progress=False)
    assert ro.env_id == "CartPole-v1"
    assert ro.q_values.shape == (len(ro), 2)
    greedy = ro.q_values.argmax(axis=1)
    np.testing.assert_array_equal(ro.action, greedy)
    out = tmp_path / "trained.mp4"
    argv = [str(dqn_runs[0]), "--max-steps", "4", "--out", str(out)]
    assert render.main(argv + ["--quiet"]) == 0
    assert _read(out).shape[0] == min(4, len(ro))


def test_user_errors():
    with pytest.raises(RLTeachError, match="env_id"):
        render.rollout("random")
    with pytest.raises(RLTeachError, match="side_by_side"):
        render.rollout("random", "CartPole-v1", side_by_side=True)
    with pytest.raises(RLTeachError, match="does not exist"):
        render.rollout("/no/such/run", "CartPole-v1")
    with pytest.raises(RLTeachError, match="episodes"):
        render.rollout("random", "CartPole-v1", episodes=0)
    with pytest.raises(RLTeachError, match="width"):
        render.rollout("random", "CartPole-v1", width=-3)
    with pytest.raises(RLTeachError, match="policy must be"):
        render.rollout(42, "CartPole-v1")
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(RLTeachError, match="no extension"):
        render.write_video(frames, "video", fps=10)
    with pytest.raises(RLTeachError, match="fps"):
        render.write_video(frames, "video.mp4")


def test_write_video_pads_odd_sizes_and_is_atomic(tmp_path, monkeypatch):
    frames = np.random.default_rng(0).integers(0, 255, (3, 9, 11, 3))
    out = render.write_video(frames.astype(np.uint8), tmp_path / "o.mp4", 5)
    assert _read(out).shape == (3, 10, 12, 3)

    def broken():
        yield frames[0].astype(np.uint8)
        raise RuntimeError("renderer died")

    with pytest.raises(RuntimeError, match="renderer died"):
        render.write_video(broken(), tmp_path / "b.mp4", 5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.mp4"]


# -- ffmpeg ---------------------------------------------------------------


def test_missing_ffmpeg_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setattr(headless, "_imageio_ffmpeg_exe", lambda: None)
    monkeypatch.setattr(headless.shutil, "which", lambda name: None)
    with pytest.raises(RLTeachError, match=r"imageio-ffmpeg==0\.7\.0"):
        headless.find_ffmpeg()
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    with pytest.raises(RLTeachError, match="apt-get install ffmpeg"):
        render.write_video(frames, tmp_path / "v.mp4", fps=10)
    assert not list(tmp_path.iterdir())


def test_ffmpeg_falls_back_to_the_system_one(monkeypatch):
    chosen = []
    monkeypatch.setattr(headless, "_FFMPEG", None)
    monkeypatch.setattr(headless, "_imageio_ffmpeg_exe", lambda: None)
    monkeypatch.setattr(
        headless.shutil, "which", lambda name: f"/usr/bin/{name}"
    )
    monkeypatch.setattr(mediapy, "set_ffmpeg", chosen.append)
    assert headless.find_ffmpeg() == "/usr/bin/ffmpeg"
    assert chosen == ["/usr/bin/ffmpeg"]


def test_imageio_ffmpeg_is_found():
    import imageio_ffmpeg

    assert headless.find_ffmpeg() == imageio_ffmpeg.get_ffmpeg_exe()


# -- OpenGL ---------------------------------------------------------------


@pytest.fixture
def fresh_gl(monkeypatch):
    monkeypatch.setattr(headless, "_GL_OK", None)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    monkeypatch.setattr(headless, "_user_chose_backend", lambda: False)
    return monkeypatch


def test_failing_gl_says_what_to_install(fresh_gl):
    fresh_gl.setattr(headless, "_mujoco_imported", lambda: False)
    fresh_gl.setattr(
        headless, "_probe_subprocess", lambda b: (False, f"no {b} here")
    )
    with pytest.raises(RLTeachError) as info:
        headless.ensure_gl()
    msg = str(info.value)
    assert "libegl1 libgl1-mesa-dri" in msg and "libosmesa6" in msg
    assert "no egl here" in msg and "no osmesa here" in msg


def test_failing_gl_inside_a_rollout(fresh_gl):
    fresh_gl.setattr(headless, "_mujoco_imported", lambda: True)
    fresh_gl.setattr(
        headless,
        "_probe_in_process",
        lambda: (False, "FatalError: gladLoadGL error"),
    )
    fresh_gl.setattr(headless, "_probe_subprocess", lambda b: (False, "x"))
    with pytest.raises(RLTeachError, match="libosmesa6"):
        render.rollout("random", "Hopper-v5", max_steps=1, progress=False)


def test_gl_falls_back_to_osmesa(fresh_gl):
    fresh_gl.setattr(headless, "_mujoco_imported", lambda: False)
    fresh_gl.setattr(
        headless, "_probe_subprocess", lambda b: (b == "osmesa", "no egl")
    )
    with pytest.warns(RuntimeWarning, match="osmesa"):
        assert headless.ensure_gl() == "osmesa"
    import os

    assert os.environ["MUJOCO_GL"] == "osmesa"


def test_gl_no_fallback_when_the_user_chose(fresh_gl):
    fresh_gl.setattr(headless, "_user_chose_backend", lambda: True)
    fresh_gl.setattr(headless, "_mujoco_imported", lambda: False)
    probed = []

    def probe(backend):
        probed.append(backend)
        return backend == "osmesa", "no egl"

    fresh_gl.setattr(headless, "_probe_subprocess", probe)
    with pytest.raises(RLTeachError, match="MUJOCO_GL=egl"):
        headless.ensure_gl()
    assert probed == ["egl"]


def test_gl_works_here():
    assert headless.ensure_gl() in ("egl", "osmesa", "glfw")
    ok, why = headless._probe_in_process()
    assert ok, why


def test_show_and_gif(tmp_path):
    ro = render.rollout(
        "random",
        "CartPole-v1",
        max_steps=3,
        width=60,
        height=40,
        progress=False,
    )
    html = render.show(ro, return_html=True)
    assert "<video" in html
    gif = render.write_video(ro, tmp_path / "c.gif")
    assert _read(gif).shape == (len(ro), 40, 60, 3)
