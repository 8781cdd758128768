"""Pose regressor (METHOD §4): checkpoint layout, preprocessing, cached inference, loading, training."""
from __future__ import annotations

import contextlib
import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import shared_seq
from profusion_live.errors import ConfigError
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.tracking.regressor import (
    CONFIGS,
    PoseNet,
    PoseRegressor,
    build_model,
    count_parameters,
    default_dtype,
    load_regressor,
    preprocess,
    preprocess_full,
    rotation_from_9d,
)
from profusion_live.tracking.regressor.train import (
    TrainConfig,
    load_sequences,
    make_pairs,
    pose_loss,
    split_pairs,
    train,
)



@contextlib.contextmanager
def _threads(n: int):
    # Small models on a CPU shared with other jobs run far faster on one thread than on two.
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


# -- the released layout --------------------------------------------------------------------------


def _expected_vitl_table() -> dict[str, tuple[int, ...]]:
    """Key -> shape of the released flat state_dict, written out from METHOD §4 independently of model.py."""
    E, D, H, L = 1024, 768, 1024, 4
    t: dict[str, tuple[int, ...]] = {"patch_embed.proj.weight": (E, 3, 16, 16), "patch_embed.proj.bias": (E,)}

    def ln(p: str, n: int) -> None:
        t[p + ".weight"], t[p + ".bias"] = (n,), (n,)

    def lin(p: str, o: int, i: int) -> None:
        t[p + ".weight"], t[p + ".bias"] = (o, i), (o,)

    for b in range(24):
        p = f"enc_blocks.{b}."
        ln(p + "norm1", E); ln(p + "norm2", E)
        lin(p + "attn.qkv", 3 * E, E); lin(p + "attn.proj", E, E)
        lin(p + "mlp.fc1", L * E, E); lin(p + "mlp.fc2", E, L * E)
    ln("enc_norm", E)
    lin("decoder_embed", D, E)
    for stack in (1, 2):
        for b in range(12):
            p = f"mv_dec_blocks{stack}.{b}."
            for n in ("norm1", "norm2", "norm3", "norm_y"):
                ln(p + n, D)
            lin(p + "attn.qkv", 3 * D, D); lin(p + "attn.proj", D, D)
            for n in ("projq", "projk", "projv", "proj"):
                lin(p + "cross_attn." + n, D, D)
            lin(p + "mlp.fc1", L * D, D); lin(p + "mlp.fc2", D, L * D)
    ln("dec_norm", D)
    t["void_pe_token"] = (1, 1, D)
    t["ponit_embedder.weight"], t["ponit_embedder.bias"] = (D, 3, 16, 16), (D,)
    h = "pose_downstream_head2."
    lin(h + "proj", H, D)
    for r in range(2):
        for c in (1, 2, 3):
            t[f"{h}res_conv.{r}.res_conv{c}.weight"], t[f"{h}res_conv.{r}.res_conv{c}.bias"] = (H, H, 1, 1), (H,)
    lin(h + "more_mlps.0", H, H); lin(h + "more_mlps.2", H, H)
    lin(h + "fc_t", 3, H); lin(h + "fc_rot", 9, H)
    return t


def test_vitl_state_dict_matches_released_layout_on_meta():
    with torch.device("meta"):
        m = PoseNet(CONFIGS["vitl"])
    got = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    want = _expected_vitl_table()
    assert sorted(set(want) - set(got)) == [] and sorted(set(got) - set(want)) == []
    assert {k: v for k, v in got.items() if want[k] != v} == {}
    n = count_parameters(m)
    assert abs(n - 5.4e8) < 0.1 * 5.4e8, n


def test_rotation_from_9d_is_a_rotation():
    g = torch.Generator().manual_seed(0)
    m = torch.randn(64, 9, generator=g)
    m[0] = torch.eye(3).flatten()
    m[1] = torch.diag(torch.tensor([1.0, 1.0, -1.0])).flatten()  # a reflection: det must be fixed
    R = rotation_from_9d(m)
    eye = torch.eye(3).expand(64, 3, 3)
    assert torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-5)
    assert torch.allclose(torch.det(R), torch.ones(64), atol=1e-5)
    assert torch.allclose(R[0], torch.eye(3), atol=1e-6)
    # gradient flows
    x = torch.randn(4, 9, requires_grad=True)
    rotation_from_9d(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_pose_loss_zero_at_truth_and_geodesic():
    R = rotation_from_9d(torch.randn(3, 9))
    t = torch.randn(3, 3)
    loss, ang, terr = pose_loss(R, t, R, t)
    assert float(loss) < 1e-2 and float(terr.max()) == 0.0
    c, s = np.cos(0.3), np.sin(0.3)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)[None]
    _, ang, _ = pose_loss(torch.eye(3)[None], torch.zeros(1, 3), Rz, torch.tensor([[0.0, 0.0, 0.2]]))
    assert abs(float(ang) - 0.3) < 1e-4


# -- preprocessing --------------------------------------------------------------------------------


def _frame(depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics, index: int = 0) -> RGBDFrame:
    return RGBDFrame(index=index, timestamp=float(index), depth=depth, color=color, intrinsics=intr)


def test_preprocess_real_frame_centres_principal_point_and_backprojects():
    from profusion_live.datasets import open_dataset

    fr = open_dataset(shared_seq("tum_fr1_desk_first9"))[0]
    pre = preprocess_full(fr)
    img, xyz = preprocess(fr)
    assert img.shape == (3, 224, 224) and xyz.shape == (3, 224, 224)
    assert img.dtype == torch.float32 and -1.0 <= float(img.min()) and float(img.max()) <= 1.0
    assert float(img.max()) - float(img.min()) > 1.0  # a real image, not flat
    k = pre.intrinsics
    assert abs(k.cx - 111.5) <= 1.0 and abs(k.cy - 111.5) <= 1.0  # principal point at the crop centre
    # both sides were resized to >= 224: the focal length shrank by 224 / 449 (TUM fr1 crop is 637x449)
    assert abs(k.fy / fr.intrinsics.fy - 224 / 449) < 0.01
    z = xyz[2].numpy()
    valid = z > 0
    assert valid.mean() > 0.8 and np.all(xyz.numpy()[:, ~valid] == 0)
    # XYZ is metric and consistent with the original frame: project back with the original intrinsics
    # and compare with the original depth there (nearest resampling -> the same source pixel).
    P = xyz.numpy()[:, valid]
    K = fr.intrinsics
    u = np.round(P[0] / P[2] * K.fx + K.cx).astype(int)
    v = np.round(P[1] / P[2] * K.fy + K.cy).astype(int)
    inside = (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    assert inside.mean() > 0.999
    d0 = fr.depth[v[inside], u[inside]]
    match = np.abs(d0 - P[2][inside]) < 1e-4
    assert match.mean() > 0.9, match.mean()


def test_preprocess_off_centre_principal_point():
    H, W = 240, 320
    intr = Intrinsics(200.0, 200.0, 100.0, 140.0, W, H)  # crop 200 x 200 around (100, 140)
    depth = np.full((H, W), 2.0, np.float32)
    depth[:10] = 0.0
    color = np.zeros((H, W, 3), np.uint8)
    color[:, :100] = 255  # left of the principal point white
    pre = preprocess_full(_frame(depth, color, intr))
    k = pre.intrinsics
    assert abs(k.cx - 111.5) <= 1.0 and abs(k.cy - 111.5) <= 1.0
    assert abs(k.fx - 200.0 * 224 / 200) < 1e-6
    assert float(pre.img[:, :, :100].mean()) > 0.95 and float(pre.img[:, :, 124:].mean()) < -0.95
    assert np.allclose(pre.xyz[2].numpy(), 2.0)  # rows y < 10 lie outside the crop (y0 = 40)


def test_preprocess_without_color_is_grey():
    intr = Intrinsics(300.0, 300.0, 160.0, 120.0, 320, 240)
    img, xyz = preprocess(_frame(np.ones((240, 320), np.float32), None, intr))
    assert float(img.abs().max()) == 0.0 and float(xyz[2].min()) == 1.0


# -- inference ------------------------------------------------------------------------------------


def _synthetic_frames(n: int) -> list[RGBDFrame]:
    rng = np.random.default_rng(0)
    intr = Intrinsics(250.0, 250.0, 160.0, 120.0, 320, 240)
    out = []
    for i in range(n):
        depth = (1.0 + rng.random((240, 320))).astype(np.float32)
        color = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
        out.append(_frame(depth, color, intr, i))
    return out


def test_default_dtype():
    assert default_dtype("cuda") == torch.float32
    native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
    assert default_dtype("cpu") == (torch.bfloat16 if native and torch.backends.mkldnn.is_available() else torch.float32)


def test_cached_inference_encodes_each_frame_once_and_matches_forward():
    torch.manual_seed(0)
    frames = _synthetic_frames(5)
    with _threads(1):
        model = build_model("tiny")
        reg = PoseRegressor(model, device="cpu", dtype=torch.float32)
        Ts = [reg.relative_pose(a, b) for a, b in itertools.pairwise(frames)]
        assert model.encoded_images == 5 and reg.stats["encoded_frames"] == 5 and reg.stats["pairs"] == 4
        for T in Ts:
            assert T.shape == (4, 4) and T.dtype == np.float64
            assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5) and np.allclose(T[3], [0, 0, 0, 1])
        # the cache changes nothing: the full two-view forward gives the same poses
        i1, x1 = preprocess(frames[2])
        i2, x2 = preprocess(frames[3])
        with torch.no_grad():
            R, t = model(i1[None], x1[None], i2[None], x2[None])
        assert np.allclose(Ts[2][:3, :3], R[0].numpy(), atol=1e-4) and np.allclose(Ts[2][:3, 3], t[0].numpy(), atol=1e-4)
        # without the cache every pair encodes both frames
        model.encoded_images = 0
        plain = PoseRegressor(model, device="cpu", dtype=torch.float32, cache=False)
        Tp = [plain.relative_pose(a, b) for a, b in itertools.pairwise(frames)]
        assert model.encoded_images == 8
        assert all(np.allclose(a, b, atol=1e-5) for a, b in zip(Ts, Tp))


def test_bf16_inference_runs_and_stays_close_to_fp32():
    torch.manual_seed(1)
    f = _synthetic_frames(2)
    with _threads(1):
        model = build_model("tiny")
        T32 = PoseRegressor(model, device="cpu", dtype=torch.float32).relative_pose(f[0], f[1])
        T16 = PoseRegressor(model, device="cpu", dtype=torch.bfloat16).relative_pose(f[0], f[1])
    assert np.isfinite(T16).all() and np.allclose(T16[:3, :3] @ T16[:3, :3].T, np.eye(3), atol=1e-5)
    assert np.abs(T16[:3, 3] - T32[:3, 3]).max() < 0.1


# -- loading --------------------------------------------------------------------------------------


def test_load_regressor_accepts_wrapped_and_prefixed_state_dicts(tmp_path, caplog):
    torch.manual_seed(2)
    f = _synthetic_frames(2)
    with _threads(1):
        model = build_model("tiny")
        want = PoseRegressor(model, device="cpu", dtype=torch.float32).relative_pose(f[0], f[1])
        sd = {f"module.{k}": v for k, v in model.state_dict().items()}
        torch.save({"model": sd, "epoch": 3}, tmp_path / "wrapped.pth")
        got = load_regressor(tmp_path / "wrapped.pth", "tiny", dtype=torch.float32).relative_pose(f[0], f[1])
        assert np.allclose(got, want, atol=1e-5)
        # a flat state_dict of another size than the arch named: the fitting config is used, with a warning
        torch.save(model.state_dict(), tmp_path / "flat.pth")
        got = load_regressor(tmp_path / "flat.pth", "vitl", dtype=torch.float32).relative_pose(f[0], f[1])
        assert np.allclose(got, want, atol=1e-5) and "fit architecture 'tiny'" in caplog.text
        # a reference stack without cross-attention weights (plain blocks) also loads
        plain = PoseNet(replace(CONFIGS["tiny"], ref_cross_params=False))
        assert not any(k.startswith("mv_dec_blocks1.0.cross_attn") for k in plain.state_dict())
        torch.save(plain.state_dict(), tmp_path / "plain.pth")
        assert load_regressor(tmp_path / "plain.pth", "tiny").model.cfg.ref_cross_params is False


def test_load_regressor_errors_name_the_keys(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_regressor(tmp_path / "nope.pth", "vitl")
    sd = build_model("tiny").state_dict()
    del sd["ponit_embedder.weight"]
    sd["extra.head.weight"] = torch.zeros(2)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(ConfigError, match=r"missing: ponit_embedder\.weight.*unexpected: extra\.head\.weight"):
        load_regressor(tmp_path / "bad.pth", "tiny")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="cannot read"):
        load_regressor(tmp_path / "junk.pth", "tiny")
    with pytest.raises(ConfigError, match="unknown regressor architecture"):
        torch.save(build_model("tiny").state_dict(), tmp_path / "ok.pth")
        load_regressor(tmp_path / "ok.pth", "vitxl")


# -- training -------------------------------------------------------------------------------------


def test_make_pairs_respects_limits():
    n = 30
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * 0.05  # 5 cm per frame along x
    p = make_pairs(poses, np.arange(n), max_angle_deg=10, max_dist_m=0.12, max_gap=10)
    gaps = np.abs(p[:, 1] - p[:, 0])
    assert len(p) == 2 * ((n - 1) + (n - 2)) and gaps.max() == 2  # gaps 1 and 2 in both directions


def test_training_tiny_loss_falls_then_resumes(tmp_path):
    seqs = load_sequences([shared_seq("tum_fr1_desk_first9")])
    cfg = TrainConfig(arch="tiny", steps=40, batch=4, lr=1e-3, warmup=4, max_angle_deg=30, max_dist_m=0.5,
                      val_split=0.25, val_every=40, ckpt_every=20)
    tr, va = split_pairs(seqs, cfg)
    assert len(tr) >= 20 and len(va) > 0
    va_frames = set(va.rows[:, 1:].ravel().tolist())
    assert not va_frames & set(tr.rows[:, 1:].ravel().tolist())  # no validation frame is trained on
    with _threads(1):
        rep = train(cfg, seqs, tmp_path / "run")
        first, last = np.mean(rep["losses"][:3]), np.mean(rep["losses"][-5:])
        assert last < 0.5 * first, (first, last)
        assert rep["val"] and {"rot_deg_median", "trans_cm_median"} <= set(rep["val"][-1])
        ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
        assert ck["step"] == 40 and {"model", "optimizer", "config"} <= set(ck)
        assert not list((tmp_path / "run").glob(".*tmp*"))  # atomic writes leave no temp files
        rep2 = train(replace(cfg, steps=44), seqs, tmp_path / "run", resume=tmp_path / "run" / "last.pt")
        assert rep2["step"] == 44 and len(rep2["losses"]) == 44 and rep2["losses"][:40] == rep["losses"]
        # the trained weights load into the tracker's hook (config read from the file, not the arch)
        reg = load_regressor(rep2["weights"], "vitl")
        assert reg.model.cfg == CONFIGS["tiny"]
    with pytest.raises(ConfigError, match="different architecture"):
        train(replace(cfg, arch="vits", steps=1), seqs, tmp_path / "run", resume=tmp_path / "run" / "last.pt")


def test_cli_train_regressor_reports_user_errors_in_one_line(tmp_path, capsys):
    from profusion_live.cli.main import main

    assert main(["train-regressor", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("profusion: error:") and "\n" not in err
    data = shared_seq("tum_fr1_desk_first9")
    assert main(["train-regressor", str(data), "--out", str(tmp_path / "o"), "--arch", "huge"]) == 1
    assert "unknown --arch" in capsys.readouterr().err
    assert main(["train-regressor", str(data), "--out", str(tmp_path / "o"), "--max-angle-deg", "0.001",
                 "--max-dist-m", "0.0001", "--arch", "tiny"]) == 1
    assert "no training pair" in capsys.readouterr().err
