"""Top-down renderer, video writing, and the `mpp render` / `mpp demo` commands."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from PIL import Image

from mpp_env.cli import main
from mpp_env.data import PolylineType, Scenario, polylines_from_list, write_store
from mpp_env.data.random_scenario import random_scenario
from mpp_env.visualization import Renderer, log_replay_frames, render_frame, save_picture, write_video
from mpp_env.visualization import render as render_module
from mpp_env.visualization.video import VideoBackendError, mp4_available

SIZE = 400  # pixels; with VIEW metres this is 10 px/m, so world (x, y) -> pixel (200 + 10x, 200 - 10y)
VIEW = 40.0


def scene(
    xy: list[tuple[float, float]],
    heading: list[float] | None = None,
    polylines: list[np.ndarray] | None = None,
    types: list[int] | None = None,
    steps: int = 5,
) -> Scenario:
    """A small hand-built scene: agents standing still at `xy`, 4.5 m x 2 m, agent 0 the sdc."""
    n = len(xy)
    pos = np.broadcast_to(np.asarray(xy, np.float32)[:, None], (n, steps, 2))
    head = np.broadcast_to(np.asarray(heading or [0.0] * n, np.float32)[:, None], (n, steps))
    lines = polylines or []
    return Scenario(
        scenario_id=f"hand-{n}",
        source="test",
        dt=0.1,
        current_index=1,
        sdc_index=0,
        xy=pos,
        z=np.zeros((n, steps)),
        heading=head,
        velocity=np.zeros((n, steps, 2)),
        size=np.broadcast_to(np.array([4.5, 2.0, 1.5]), (n, steps, 3)),
        valid=np.ones((n, steps), bool),
        object_type=np.ones(n),
        track_id=np.arange(n),
        tracks_to_predict=np.arange(n),
        speed_limit=np.zeros(len(lines)),
        **polylines_from_list(lines, types or []),
    ).validate()


def pixel(frame: np.ndarray, x: float, y: float) -> np.ndarray:
    return frame[int(round(SIZE / 2 - 10 * y)), int(round(SIZE / 2 + 10 * x))].astype(int)


def draw(sc: Scenario, step: int = 1, **kwargs: object) -> np.ndarray:
    return render_frame(sc, step, center=(0.0, 0.0), view_size_m=VIEW, width=SIZE, height=SIZE, **kwargs)


def test_frame_shape_and_dtype() -> None:
    sc = random_scenario(0, num_tracks=10, num_map_points=800, num_polylines=40)
    frame = render_frame(sc, sc.current_index)
    assert frame.shape == (512, 512, 3) and frame.dtype == np.uint8
    wide = render_frame(sc, 0, width=320, height=200, view_size_m=50.0)
    assert wide.shape == (200, 320, 3) and wide.dtype == np.uint8
    assert wide.flags.writeable and wide.flags.c_contiguous


def test_agent_colours_controlled_simulated_logged() -> None:
    sc = scene([(0.0, 0.0), (10.0, 0.0), (-10.0, 5.0)])
    frame = draw(sc, controlled=np.array([True, False, False]))
    # Sample the rear half of each box (the heading tick runs from the centre to the front).
    assert (pixel(frame, -1.2, 0.5) == render_module.CONTROLLED).all()
    assert (pixel(frame, 8.8, 0.5) == render_module.LOGGED).all()
    assert (pixel(frame, 5.0, -8.0) == render_module.BACKGROUND).all()
    # Indices work like a mask; an agent moved off its logged position is drawn as a sim agent.
    xy = sc.xy[:, 1].copy()
    xy[1] = (0.0, -8.0)
    moved = draw(sc, controlled=[0], xy=xy)
    assert (pixel(moved, -1.2, -7.5) == render_module.SIMULATED).all()
    assert (pixel(moved, 8.8, 0.5) == render_module.BACKGROUND).all()
    assert (pixel(moved, -11.2, 5.5) == render_module.LOGGED).all()
    # Nothing controlled: agent 0 is a log agent; an explicit `simulated` mask wins over the inference.
    plain = draw(sc, simulated=np.array([False, False, True]))
    assert (pixel(plain, -1.2, 0.5) == render_module.LOGGED).all()
    assert (pixel(plain, -11.2, 5.5) == render_module.SIMULATED).all()
    # Invalid agents are not drawn; a heading of +90 degrees turns the box.
    hidden = draw(sc, valid=np.array([True, False, True]), heading=np.array([np.pi / 2, 0.0, 0.0]))
    assert (pixel(hidden, 8.8, 0.5) == render_module.BACKGROUND).all()
    assert (pixel(hidden, 0.5, -1.5) == render_module.LOGGED).all()  # along the turned box
    assert (pixel(hidden, -1.8, 0.0) == render_module.BACKGROUND).all()  # where its rear was


def test_view_follows_the_controlled_agent_by_default() -> None:
    sc = scene([(0.0, 0.0), (30.0, 12.0)])
    frame = render_frame(sc, 1, controlled=[1], view_size_m=VIEW, width=SIZE, height=SIZE)
    assert (frame[SIZE // 2 - 5, SIZE // 2 - 12] == render_module.CONTROLLED).all()


def forecast(prob_up: float = 0.9) -> dict[str, np.ndarray]:
    """One agent at the origin, two modes: up (+y) with prob_up, down (-y) with the rest; 15 m over 30 steps."""
    t = np.linspace(0.5, 15.0, 30)
    up = np.stack([np.zeros_like(t), t], -1)
    means = np.stack([up, -up])[None]  # [1, 2, 30, 2]
    return {"means": means, "probs": np.array([[prob_up, 1 - prob_up]])}


def test_forecasts_change_the_picture_hue_by_time_opacity_by_probability() -> None:
    sc = scene([(20.0, 0.0)])  # the agent itself out of the way
    base = draw(sc)
    fc = forecast(0.9)
    frame = draw(sc, forecasts=fc)
    assert not np.array_equal(base, frame)
    bg = np.array(render_module.BACKGROUND)
    near_up, near_down = pixel(frame, 0.0, 3.0), pixel(frame, 0.0, -3.0)
    # The likelier mode is more opaque: further from the background colour.
    assert np.abs(near_up - bg).sum() > np.abs(near_down - bg).sum() > 0
    # Hue by time: green near the start, magenta (red + blue over green) near the horizon.
    far_up = pixel(frame, 0.0, 12.0)
    assert near_up[1] > near_up[0] and near_up[1] > near_up[2]
    assert far_up[0] > far_up[1] and far_up[2] > far_up[1]
    # A mask hides an agent's forecasts.
    assert np.array_equal(draw(sc, forecasts={**fc, "mask": np.array([False])}), base)


def test_covariance_ellipses_in_both_layouts() -> None:
    sc = scene([(20.0, 0.0)])
    fc = forecast(0.6)
    sigma = np.broadcast_to(np.linspace(0.5, 3.0, 30)[None, None, :, None], (1, 2, 30, 2))
    rho = np.full((1, 2, 30, 1), 0.3)
    params = np.concatenate([sigma, rho], -1)  # (sigma_x, sigma_y, rho)
    sx, sy, r = params[..., 0], params[..., 1], params[..., 2]
    matrices = np.stack([np.stack([sx * sx, r * sx * sy], -1), np.stack([r * sx * sy, sy * sy], -1)], -2)
    without = draw(sc, forecasts={**fc, "covariances": params})
    with_params = draw(sc, forecasts={**fc, "covariances": params}, show_covariance=True)
    with_matrices = draw(sc, forecasts={**fc, "covariances": matrices}, show_covariance=True)
    assert not np.array_equal(without, with_params)
    assert np.array_equal(with_params, with_matrices)
    with pytest.raises(ValueError, match="covariances"):
        draw(sc, forecasts={**fc, "covariances": np.zeros((1, 2, 30, 4))}, show_covariance=True)


def test_route_is_drawn() -> None:
    sc = scene([(20.0, 0.0)])
    frame = draw(sc, route=np.array([[-15.0, -10.0], [15.0, -10.0]]))
    assert not (pixel(frame, 0.0, -10.0) == render_module.BACKGROUND).all()
    assert (pixel(frame, 0.0, -14.0) == render_module.BACKGROUND).all()


def test_map_polylines_by_type() -> None:
    x = np.linspace(-30.0, 30.0, 61)
    lines = [
        np.stack([x, np.full_like(x, 8.0)], -1),  # road edge
        np.stack([x, np.full_like(x, -8.0)], -1),  # solid yellow
        np.array([[-3.0, -3.0], [3.0, -3.0], [3.0, 3.0], [-3.0, 3.0]]),  # crosswalk
    ]
    types = [PolylineType.ROAD_EDGE_BOUNDARY, PolylineType.ROAD_LINE_SOLID_SINGLE_YELLOW, PolylineType.CROSSWALK]
    frame = draw(scene([(20.0, 15.0)], polylines=lines, types=[int(t) for t in types]))
    bg = np.array(render_module.BACKGROUND)
    edge, yellow, crosswalk = pixel(frame, 0.0, 8.0), pixel(frame, 0.0, -8.0), pixel(frame, 0.0, 0.0)
    assert edge.sum() < bg.sum() - 60  # dark
    assert yellow[0] > bg[0] + 60 and yellow[2] < yellow[0] - 60  # yellow
    assert (crosswalk > bg + 20).all()  # translucent white fill
    assert (pixel(frame, 0.0, 14.0) == bg).all()
    # Every polyline type renders (random types over a WOMD-like point cloud).
    sc = random_scenario(3, num_tracks=5, num_map_points=3000, num_polylines=200)
    assert render_frame(sc, 0, width=128, height=128).shape == (128, 128, 3)


def test_background_cache_reused() -> None:
    renderer = Renderer()
    sc = random_scenario(1, num_tracks=6, num_map_points=500, num_polylines=20)
    renderer.render(sc, 0)
    bg = renderer.background(sc, 512 / 80.0, 0.5 * 512 / (512 / 80.0))
    assert renderer.cache_info() == {"hits": 1, "misses": 1, "size": 1}
    for step in range(1, 5):
        renderer.render(sc, step)
    assert renderer.cache_info()["hits"] == 5 and renderer.cache_info()["misses"] == 1
    # The same scene read again (new arrays, same content) hits; its cached surface is the same object.
    copy = sc.replace(points=sc.points.copy(), polyline_type=sc.polyline_type.copy())
    assert renderer.background(copy, 512 / 80.0, 40.0) is bg
    # Another scale or another scene is a new background.
    renderer.render(sc, 0, view_size_m=40.0)
    renderer.render(random_scenario(2, num_tracks=6, num_map_points=500, num_polylines=20), 0)
    assert renderer.cache_info()["misses"] == 3 and renderer.cache_info()["size"] == 3
    small = Renderer(max_cached=1)
    small.render(sc, 0)
    small.render(random_scenario(2, num_tracks=6, num_map_points=500, num_polylines=20), 0)
    assert small.cache_info()["size"] == 1


def test_bad_input_names_the_argument() -> None:
    sc = scene([(0.0, 0.0), (5.0, 0.0)])
    with pytest.raises(ValueError, match="xy"):
        draw(sc, xy=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="step"):
        render_frame(sc, 99)
    with pytest.raises(ValueError, match="controlled"):
        draw(sc, controlled=[5])
    with pytest.raises(ValueError, match="probs"):
        draw(sc, forecasts={"means": np.zeros((1, 2, 3, 2))})
    # Non-finite simulated states and forecasts are skipped, not drawn or raised.
    xy = sc.xy[:, 1].copy()
    xy[1] = np.nan
    fc = forecast()
    fc["means"] = fc["means"].copy()
    fc["means"][0, 1, 3] = np.inf
    assert draw(sc, xy=xy, forecasts=fc).shape == (SIZE, SIZE, 3)


def test_log_replay_frames_follow_the_sdc() -> None:
    sc = random_scenario(4, num_tracks=6, num_steps=12, num_map_points=400, num_polylines=10)
    sc = sc.replace(valid=np.ones_like(sc.valid), size=np.broadcast_to(np.array([4.5, 2.0, 1.6]), sc.size.shape))
    frames = list(log_replay_frames(sc, width=96, height=96))
    assert len(frames) == 12 and all(f.shape == (96, 96, 3) for f in frames)
    red = np.all(frames[5] == render_module.CONTROLLED, axis=-1)
    assert red[40:56, 40:56].any()


def test_gif_picture_and_mp4(tmp_path) -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    gif = write_video(frames, tmp_path / "v.gif", fps=5)
    with Image.open(gif) as im:
        assert im.n_frames == 3 and im.size == (64, 48)
        assert im.info["duration"] == 200
    png = save_picture(frames[0], tmp_path / "p.png")
    assert np.array_equal(np.asarray(Image.open(png).convert("RGB")), frames[0])
    with pytest.raises(ValueError, match="extension"):
        write_video(frames, tmp_path / "v.txt")
    with pytest.raises(ValueError, match="RGB frame"):
        write_video([np.zeros((4, 4), np.uint8)], tmp_path / "bad.gif")
    if mp4_available() is None:
        with pytest.raises(VideoBackendError, match="imageio-ffmpeg"):
            write_video(frames, tmp_path / "v.mp4")
    else:
        assert write_video(frames, tmp_path / "v.mp4").stat().st_size > 0


@pytest.fixture()
def small_store(tmp_path):
    scenes = [
        random_scenario(i, num_tracks=8, num_steps=15, num_map_points=600, num_polylines=30) for i in range(2)
    ]
    return write_store(tmp_path / "store", scenes)


def test_mpp_render_cli(small_store, tmp_path, capsys) -> None:
    store = str(small_store.path)
    out = tmp_path / "replay.gif"
    assert main(["render", store, "--scenario", "random-1", "--out", str(out), "--size", "64", "--fps", "5"]) == 0
    with Image.open(out) as im:
        assert im.n_frames == 15 and im.size == (64, 64)
    assert main(["render", store, "--out", str(tmp_path / "first.png"), "--size", "80"]) == 0
    assert Image.open(tmp_path / "first.png").size == (80, 80)
    assert "wrote" in capsys.readouterr().out
    assert main(["render", store, "--scenario", "nope", "--out", str(tmp_path / "x.gif")]) == 2
    assert "no scenario 'nope'" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "missing"), "--out", str(tmp_path / "x.gif")]) == 2
    assert main(["render", store, "--out", str(tmp_path / "x.txt")]) == 2
    mp4 = main(["render", store, "--out", str(tmp_path / "x.mp4"), "--size", "64"])
    assert mp4 == (0 if mp4_available() else 2)


def test_mpp_demo_cli_replay(small_store, tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--data", str(small_store.path), "--out", str(out), "--replay-only"]) == 0
    printed = capsys.readouterr().out
    assert (out / "random-0.png").is_file() and (out / "random-0.gif").is_file()
    assert "scenario 'random-0' (random, random): 8 tracks" in printed
    assert "wrote" in printed and "total" in printed
    assert main(["demo", "--data", str(small_store.path), "--out", str(out), "--scenario", "missing"]) == 2


def test_demo_falls_back_to_replay_when_the_env_cannot_be_made(small_store, tmp_path, monkeypatch) -> None:
    from mpp_env.cli import demo_job as demo

    def broken_make(*args: object, **kwargs: object) -> None:
        raise gymnasium.error.NameNotFound("no MPPReplay here")

    monkeypatch.setattr(gymnasium, "make", broken_make)
    env, why = demo.make_env(str(small_store.path))
    assert env is None and "failed" in why
    result = demo.run_demo(tmp_path / "d", data=str(small_store.path))
    assert result["mode"] == "log replay" and result["frames"] == 15 and result["video"].is_file()


class FakeReplayEnv(gymnasium.Env):
    """Stands in for MPPReplay-v0: expert actions in info, rgb frames, episode metrics at the end."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self) -> None:
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Dict(
            {"ego": gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32),
             "prediction": gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32)}
        )
        self.actions: list[np.ndarray] = []
        self.reset_options: dict | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):  # noqa: ANN201
        super().reset(seed=seed)
        self.t, self.reset_options = 0, options
        return self.observation_space.sample(), {"expert_action": np.full(2, 0.5, np.float32)}

    def step(self, action):  # noqa: ANN001, ANN201
        self.actions.append(np.asarray(action))
        self.t += 1
        info = {"expert_action": np.full(2, 0.5, np.float32)}
        done = self.t >= 4
        if done:
            info["episode_metrics"] = {"collision": False, "progress": 12.5}
        return self.observation_space.sample(), 1.0, False, done, info

    def render(self) -> np.ndarray:
        frame = np.zeros((32, 32, 3), np.uint8)
        frame[:, self.t * 6 : self.t * 6 + 4] = 255  # a bar that moves: every frame differs
        return frame


def test_demo_runs_an_env_episode_when_available(small_store, tmp_path, monkeypatch, capsys) -> None:
    from mpp_env.cli import demo_job as demo

    fake = FakeReplayEnv()
    monkeypatch.setattr(demo, "make_env", lambda data, *options: (fake, ""))
    result = demo.run_demo(tmp_path / "d", scenario="random-1", data=str(small_store.path), controller="expert")
    assert result["mode"] == "MPPReplay-v0 episode" and result["frames"] == 5
    assert fake.reset_options == {"scenario": "random-1"}
    assert all(np.allclose(a, 0.5) for a in fake.actions) and len(fake.actions) == 4
    episode = result["episode"]
    assert episode["steps"] == 4 and episode["reward"] == 4.0 and episode["prediction"]
    printed = capsys.readouterr().out
    assert "episode metrics: collision=False, progress=12.5" in printed
    with Image.open(result["video"]) as im:
        assert im.n_frames == 5 and im.size == (32, 32)


def test_demo_drives_with_the_shipped_policy_on_the_real_env(small_store, tmp_path, capsys, monkeypatch) -> None:
    from mpp_env.cli import demo_job as demo

    made = []
    real_make_env = demo.make_env
    monkeypatch.setattr(demo, "make_env", lambda *args: made.append(args) or real_make_env(*args))
    result = demo.run_demo(tmp_path / "d", scenario="random-0", data=str(small_store.path), size=64)
    printed = capsys.readouterr().out
    episode = result["episode"]
    assert result["mode"] == "MPPReplay-v0 episode" and episode["controller"] == "policy (set_aware.pt)"
    assert made == [(str(small_store.path), True, {"forecast_every": 2})]  # served as its checkpoint says
    assert episode["prediction"] and "policy_error" not in episode and episode["steps"] > 0
    assert "episode metrics: collision=" in printed and "progress=" in printed
    assert result["picture"].suffix == ".png" and result["video"].is_file()


def test_demo_blind_policy_runs_without_forecasts(small_store, tmp_path) -> None:
    from mpp_env.cli import demo_job as demo

    result = demo.run_demo(tmp_path / "d", scenario="random-0", data=str(small_store.path), controller="policy_blind")
    assert result["episode"]["controller"] == "policy_blind (set_blind.pt)" and not result["episode"]["prediction"]


def test_demo_falls_back_to_the_expert_when_the_policy_cannot_be_loaded(
    small_store, tmp_path, monkeypatch, capsys
) -> None:
    from mpp_env.cli import demo_job as demo

    monkeypatch.setitem(demo.CONTROLLERS, "policy", "missing.pt")
    actor, why = demo.load_controller("policy")
    assert actor is None and "missing.pt cannot be loaded" in why
    fake = FakeReplayEnv()
    monkeypatch.setattr(demo, "make_env", lambda data, *options: (fake, ""))
    result = demo.run_demo(tmp_path / "d", scenario="random-1", data=str(small_store.path))
    assert "driving the logged expert action instead" in capsys.readouterr().out
    assert result["episode"]["controller"] == "expert_action" and all(np.allclose(a, 0.5) for a in fake.actions)
    with pytest.raises(ValueError, match="unknown controller"):
        demo.load_controller("nobody")


def test_demo_falls_back_to_the_expert_when_the_policy_cannot_read_the_env(small_store, tmp_path, monkeypatch) -> None:
    from mpp_env.cli import demo_job as demo

    fake = FakeReplayEnv()  # an observation layout the shipped policy was not built for
    monkeypatch.setattr(demo, "make_env", lambda data, *options: (fake, ""))
    result = demo.run_demo(tmp_path / "d", scenario="random-1", data=str(small_store.path))
    assert result["episode"]["controller"].startswith("expert_action (the policy failed")
    assert all(np.allclose(a, 0.5) for a in fake.actions) and len(fake.actions) == 4


def test_demo_cli_controller_option(small_store, tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    args = ["demo", "--data", str(small_store.path), "--out", str(out), "--controller", "expert"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "MPPReplay-v0: " in printed and " steps, expert_action, reward" in printed
    with pytest.raises(SystemExit):
        main(["demo", "--controller", "nobody"])


def test_mpp_env_does_not_import_policies_at_import_time() -> None:
    import subprocess
    import sys

    code = ("import sys, mpp_env.cli.demo_job, mpp_env.cli.demo; "
            "print('policies' in sys.modules, 'train' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["False", "False"]


def test_viewer_shows_frames() -> None:
    from mpp_env.visualization import Viewer

    viewer = Viewer(caption="test")
    frame = render_frame(scene([(0.0, 0.0)]), 1, width=64, height=48)
    viewer.show(frame)
    viewer.show(frame)
    assert viewer._screen is not None and viewer._screen.get_size() == (64, 48) and not viewer.closed
    viewer.close()
    with pytest.raises(ValueError, match="RGB frame"):
        viewer.show(np.zeros((4, 4), np.uint8))
