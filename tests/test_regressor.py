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
    # and compare with the original depth there. The method's nearest rule (OpenCV, src = floor(dst * W/W'))
    # and its pixel-centre intrinsics differ by up to 1/(2 s) + 1 pixels (s ~ 0.5 here): the source pixel is
    # at most 2 pixels left of / above the projection (exact rule: test_preprocess_640x480_end_to_end_...).
    P = xyz.numpy()[:, valid]
    K = fr.intrinsics
    uf, vf = P[0] / P[2] * K.fx + K.cx, P[1] / P[2] * K.fy + K.cy
    match = np.zeros(len(uf), bool)
    for u in (np.floor(uf) + k for k in (-2, -1, 0, 1)):
        for v in (np.floor(vf) + k for k in (-2, -1, 0, 1)):
            u, v = np.clip(u.astype(int), 0, K.width - 1), np.clip(v.astype(int), 0, K.height - 1)
            match |= np.abs(fr.depth[v, u] - P[2]) < 1e-4
    inside = (uf > -1) & (uf < K.width) & (vf > -1) & (vf < K.height)
    assert inside.mean() > 0.999
    assert match.mean() > 0.97, match.mean()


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
    assert abs(k.fx - 200.0 * (224 / 200 + 1e-8)) < 1e-9  # the method scales by max(224/W, 224/H) + 1e-8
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


def test_default_dtype(monkeypatch):
    """bf16 only where the CPU has native bf16 matmuls (AVX512-BF16 or AMX) and oneDNN is there; fp32 elsewhere."""
    assert default_dtype("cuda") == torch.float32 and default_dtype(torch.device("cuda", 0)) == torch.float32
    cpu, bf16 = torch.cpu, torch.backends.mkldnn
    for avx512_bf16, amx, onednn, want in [(False, False, True, torch.float32), (True, False, True, torch.bfloat16),
                                           (False, True, True, torch.bfloat16), (True, True, False, torch.float32)]:
        monkeypatch.setattr(cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        monkeypatch.setattr(cpu, "_is_amx_tile_supported", lambda v=amx: v)
        monkeypatch.setattr(bf16, "is_available", lambda v=onednn: v)
        assert default_dtype("cpu") == want, (avx512_bf16, amx, onednn)
    monkeypatch.delattr(cpu, "_is_avx512_bf16_supported")  # an older torch without the probe
    assert default_dtype("cpu") == torch.float32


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


# -- fidelity to the method (issue 11) --------------------------------------------------------------


def test_residual_block_relu_after_each_conv_none_after_the_sum():
    from profusion_live.tracking.regressor.model import ResConvBlock

    blk = ResConvBlock(2)
    with torch.no_grad():
        for c in (blk.res_conv1, blk.res_conv2):
            c.weight.copy_(torch.eye(2)[:, :, None, None])
            c.bias.zero_()
        blk.res_conv3.weight.copy_(torch.tensor([[2.0, 0.0], [0.0, 0.0]])[:, :, None, None])
        blk.res_conv3.bias.copy_(torch.tensor([-3.0, 1.0]))
    x = torch.tensor([1.0, -2.0])[None, :, None, None]
    # c1 -> relu [1, 0]; c2 -> relu [1, 0]; c3 [-1, 1] -> relu [0, 1]; + x = [1, -1]
    # (the old relu(x + c3(...)) gave [0, 0])
    assert torch.equal(blk(x)[0, :, 0, 0], torch.tensor([1.0, -1.0]))


def test_pose_head_runs_fp32_on_fp32_tokens_under_bf16():
    torch.manual_seed(3)
    model = build_model("tiny")
    ref = PoseNet(CONFIGS["tiny"])
    ref.load_state_dict(model.state_dict())
    model.to(torch.bfloat16)
    head = model.pose_downstream_head2
    assert all(p.dtype == torch.float32 for p in head.parameters())
    assert model.decoder_embed.weight.dtype == torch.bfloat16
    tok = torch.randn(1, CONFIGS["tiny"].grid ** 2, CONFIGS["tiny"].dec_dim).to(torch.bfloat16)
    with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
        R, t = head(tok)
        R32, t32 = ref.pose_downstream_head2(tok.float())
    assert R.dtype == torch.float32 and t.dtype == torch.float32
    assert torch.allclose(R, R32, atol=1e-6) and torch.allclose(t, t32, atol=1e-6)


def test_preprocess_step1_crop_on_the_rounded_principal_point():
    from profusion_live.tracking.regressor.preprocess import crop_box

    # 640x480, cx = 319.5: the old half-size min(319.5, 320.5) cropped [0, 639); now c = 320, [0, 640)
    assert crop_box(Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)) == (0, 0, 640, 480)
    # half to even: 318.5 -> 318, m = 318: [0, 636)
    assert crop_box(Intrinsics(525.0, 525.0, 318.5, 255.3, 640, 480)) == (0, 30, 636, 480)


def test_preprocess_step2_resize_floors():
    from profusion_live.tracking.regressor.preprocess import resize_size

    s, w, h = resize_size(640, 480)
    assert (w, h) == (298, 224)  # 640 * 224/480 = 298.67: floor 298 (round gave 299)
    assert abs(s - 224 / 480) < 1e-7
    for W in range(400, 700, 7):  # the 1e-8 keeps the short side at 224 despite float rounding
        for H in range(300, 500, 11):
            _, w, h = resize_size(W, H)
            assert min(w, h) == 224 and max(w, h) >= 224


def test_preprocess_step3_isotropic_intrinsics_minus_half_the_floor_margin():
    from profusion_live.tracking.regressor.preprocess import resize_size, resized_intrinsics

    s, w, h = resize_size(640, 480)
    fx, fy, cx, cy = resized_intrinsics(525.0, 520.0, 319.5, 239.5, 640, 480, s)
    assert fx / 525.0 == pytest.approx(s, abs=1e-12) and fy / 520.0 == pytest.approx(s, abs=1e-12)
    # (319.5 + 0.5) s - 0.5 (640 s - 298) - 0.5 = 148.5: the centre of the 298-wide image
    # (the old per-axis rule (c + 0.5) * 298/640 - 0.5 gave 148.5 only by luck of a 640-wide crop;
    #  on the old 639-wide crop it gave (319.5 + 0.5) * 299/639 - 0.5 = 149.24)
    assert cx == pytest.approx(148.5, abs=1e-5) and cy == pytest.approx(111.5, abs=1e-5)
    assert abs((319.5 + 0.5) * 299 / 639 - 0.5 - cx) > 0.7


def test_preprocess_step4_centre_crop_rounds_half_margin():
    from profusion_live.tracking.regressor.preprocess import centre_offset

    assert centre_offset(298) == 37 and centre_offset(224) == 0
    assert centre_offset(299) == 38  # round(37.5) half to even; the old (299 - 224) // 2 gave 37
    assert centre_offset(301) == 38  # round(38.5) -> 38


def test_preprocess_step5_depth_nearest_follows_opencv():
    import cv2

    from profusion_live.tracking.regressor.preprocess import resize_depth_nearest

    d = np.tile(np.arange(10, dtype=np.float32), (3, 1))
    got = resize_depth_nearest(d, 4, 3)
    assert got[0].tolist() == [0.0, 2.0, 5.0, 7.0]  # floor(dst * 10/4); PIL's pixel centres give 1, 3, 6, 8
    from PIL import Image

    pil = np.asarray(Image.fromarray(d, mode="F").resize((4, 3), Image.Resampling.NEAREST))
    assert pil[0].tolist() != got[0].tolist()
    rng = np.random.default_rng(0)
    big = rng.random((480, 640), dtype=np.float32)
    assert np.array_equal(resize_depth_nearest(big, 298, 224), cv2.resize(big, (298, 224),
                                                                            interpolation=cv2.INTER_NEAREST))


def test_preprocess_640x480_end_to_end_intrinsics_and_backprojection():
    H, W = 480, 640
    intr = Intrinsics(525.0, 525.0, 319.5, 239.5, W, H)
    rng = np.random.default_rng(1)
    depth = (1.0 + rng.random((H, W))).astype(np.float32)
    pre = preprocess_full(_frame(depth, None, intr))
    k = pre.intrinsics
    s = 224 / 480 + 1e-8
    assert k.fx == pytest.approx(525.0 * s) and k.cx == pytest.approx(148.5 - 37, abs=1e-5)
    assert k.cy == pytest.approx(111.5, abs=1e-5)
    # every output depth pixel is the source pixel floor((x + 37) * 640 / 298), floor(y * 480 / 224)
    xs = np.floor((np.arange(224) + 37) * (640 / 298)).astype(int)
    ys = np.floor(np.arange(224) * (480 / 224)).astype(int)
    assert np.array_equal(pre.depth, depth[ys[:, None], xs[None, :]])


def test_strict_loader_names_extra_keys_and_the_option_that_accepts_them(tmp_path, caplog):
    sd = build_model("tiny").state_dict()
    sd["depth_head.dpt.weight"] = torch.zeros(2)
    sd["depth_head.dpt.bias"] = torch.zeros(2)
    torch.save(sd, tmp_path / "extra.pth")
    with pytest.raises(ConfigError) as e:
        load_regressor(tmp_path / "extra.pth", "tiny")
    msg = str(e.value)
    assert "depth_head.dpt.weight" in msg and "depth_head.dpt.bias" in msg
    assert "regressor_ignore_keys: ['depth_head.']" in msg and "ignore_keys=('depth_head.',)" in msg
    reg = load_regressor(tmp_path / "extra.pth", "tiny", ignore_keys=("depth_head.",))
    assert reg.model.cfg == CONFIGS["tiny"]
