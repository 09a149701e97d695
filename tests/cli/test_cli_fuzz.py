"""Malformed inputs to every sub-command: exit code 2, one line on stderr, no traceback, and no
partial output left behind."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pdgp.cli import main
from pdgp.data.dataset import Dataset, save_dataset


def _dataset(n=60, joints=7, seed=0, rate=100.0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (n, joints))
    qd = rng.uniform(-1, 1, (n, joints))
    qdd = rng.uniform(-1, 1, (n, joints))
    tau = rng.standard_normal((n, joints))
    t = np.arange(n) / rate
    return Dataset(q=q, qd=qd, qdd=qdd, tau=tau, tau_true=tau.copy(), t=t, traj=np.zeros(n, dtype=np.int64))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    good = d / "good.npz"
    save_dataset(good, _dataset())
    three = d / "three_joints.npz"
    save_dataset(three, _dataset(joints=3))
    slow = d / "slow_rate.npz"
    save_dataset(slow, _dataset(rate=50.0))
    (d / "garbage.npz").write_bytes(os.urandom(2000))
    (d / "empty.npz").write_bytes(b"")
    raw = good.read_bytes()
    (d / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    np.savez(d / "missing_tau.npz", q=np.zeros((5, 7)), qd=np.zeros((5, 7)), qdd=np.zeros((5, 7)))
    arrays = {k: getattr(_dataset(), k) for k in ("q", "qd", "qdd", "tau", "tau_true", "t", "traj")}
    arrays["q"] = arrays["q"].copy()
    arrays["q"][3, 2] = np.nan
    np.savez(d / "nan.npz", **arrays)
    arrays2 = {k: getattr(_dataset(), k) for k in ("q", "qd", "qdd", "tau", "tau_true", "t", "traj")}
    arrays2["qd"] = arrays2["qd"][:-1]
    np.savez(d / "mismatched.npz", **arrays2)
    np.savez(d / "object.npz", q=np.array([object()] * 3, dtype=object))
    (d / "plain.txt").write_text("not a model\n")
    (d / "empty.csv").write_text("")
    (d / "header_only.csv").write_text("t,q1,tau1\n")
    (d / "non_numeric.csv").write_text("t,q1,tau1\n0,a,b\n0.01,1,2\n")
    (d / "ragged.csv").write_text("t,q1,tau1\n0,1,2\n0.01,1\n")
    (d / "no_tau.csv").write_text("t,q1\n" + "".join(f"{k / 100},{k}\n" for k in range(50)))
    (d / "backwards.csv").write_text("t,q1,qd1,qdd1,tau1\n" + "".join(f"{1 - k / 100},{k},0,0,1\n" for k in range(50)))
    (d / "a_dir").mkdir()
    # Outputs go to an existing, writable folder, so each case fails on the input it is about.
    (d / "out").mkdir()
    (d / "a_file").write_text("x")
    return d


def _cases(d: Path):
    good, out_model = str(d / "good.npz"), str(d / "out" / "m.npz")
    out_json = str(d / "out" / "r.json")
    f = lambda name: str(d / name)  # noqa: E731
    return [
        # robot
        ["robot", "--name", "kuka"],
        ["robot", "stray"],
        # simulate
        ["simulate", "--out", f("a_file")],
        ["simulate", "--out", f("a_file") + "/sub"],
        ["simulate", "--out", f("out/sim"), "--noise", "-1"],
        ["simulate", "--out", f("out/sim"), "--noise", "nan"],
        ["simulate", "--out", f("out/sim"), "--n-test", "0"],
        ["simulate", "--out", f("out/sim"), "--n-train", "0"],
        ["simulate", "--out", f("out/sim"), "--n-train", "4000"],
        ["simulate", "--out", f("out/sim"), "--n-control", "many"],
        ["simulate", "--out", f("out/sim"), "--seed", "1.5"],
        ["simulate"],
        # import
        ["import", "--csv", f("nope.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("empty.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("header_only.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("non_numeric.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("ragged.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("no_tau.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("backwards.csv"), "--out", f("out/i.npz")],
        ["import", "--csv", f("garbage.npz"), "--out", f("out/i.npz")],
        # fit
        ["fit", "--data", f("nope.npz"), "--out", out_model],
        ["fit", "--data", f("garbage.npz"), "--out", out_model],
        ["fit", "--data", f("empty.npz"), "--out", out_model],
        ["fit", "--data", f("truncated.npz"), "--out", out_model],
        ["fit", "--data", f("missing_tau.npz"), "--out", out_model],
        ["fit", "--data", f("nan.npz"), "--out", out_model],
        ["fit", "--data", f("mismatched.npz"), "--out", out_model],
        ["fit", "--data", f("object.npz"), "--out", out_model],
        ["fit", "--data", good, "--model", "mlp", "--out", out_model],
        ["fit", "--data", good, "--subset", "0", "--out", out_model],
        ["fit", "--data", good, "--subset", "lots", "--out", out_model],
        ["fit", "--data", good, "--subset", "1000", "--out", out_model],
        ["fit", "--data", good, "--constraints", "random:0", "--steps", "1", "--out", out_model],
        ["fit", "--data", good, "--constraints", "random:-4", "--steps", "1", "--out", out_model],
        ["fit", "--data", good, "--constraints", "sometimes", "--steps", "1", "--out", out_model],
        ["fit", "--data", good, "--constraints", "adaptive", "--adaptive-rounds", "0", "--out", out_model],
        ["fit", "--data", good, "--constraints", "adaptive", "--probe", "-5", "--out", out_model],
        ["fit", "--data", good, "--solver", "cplex", "--out", out_model],
        ["fit", "--data", good, "--margin", "-1", "--out", out_model],
        ["fit", "--data", good, "--steps", "0", "--out", out_model],
        ["fit", "--data", good, "--optimizer", "sgd", "--out", out_model],
        ["fit", "--data", good, "--noise-std", "0", "--out", out_model],
        ["fit", "--data", good, "--noise-std", "nan", "--out", out_model],
        ["fit", "--data", good, "--noise-std", "holdout", "--subset", "all", "--out", out_model],
        ["fit", "--data", good, "--noise-std", "sometimes", "--out", out_model],
        ["fit", "--data", good, "--constraints", "random:5", "--constraint-box", "limits", "--out", out_model],
        ["fit", "--data", good, "--constraints", "random:5", "--constraint-box", "joints", "--out", out_model],
        ["fit", "--data", f("three_joints.npz"), "--steps", "1", "--subset", "10", "--constraints", "random:5",
         "--constraint-box", "limits", "--robot", "panda", "--out", out_model],
        ["fit", "--data", good, "--model", "rbf", "--constraints", "train", "--steps", "1", "--out", out_model],
        # constrain
        ["constrain", "--model", f("nope.npz"), "--constraints", "train", "--out", out_model],
        ["constrain", "--model", f("garbage.npz"), "--constraints", "train", "--out", out_model],
        ["constrain", "--model", good, "--constraints", "train", "--out", out_model],
        ["constrain", "--model", f("model.npz"), "--constraints", "none", "--out", out_model],
        ["constrain", "--model", f("model.npz"), "--constraints", "random:0", "--out", out_model],
        ["constrain", "--model", f("model.npz"), "--out", out_model],
        ["constrain", "--model", f("model.npz"), "--constraints", "train", "--constraint-box", "limits",
         "--out", out_model],
        ["constrain", "--model", f("model.npz"), "--constraints", "random:5", "--constraint-box", "limits",
         "--robot", "ur5", "--out", out_model],
        # evaluate
        ["evaluate", "--model", f("nope.npz"), "--data", good],
        ["evaluate", "--model", f("garbage.npz"), "--data", good],
        ["evaluate", "--model", f("truncated.npz"), "--data", good],
        ["evaluate", "--model", good, "--data", good],
        ["evaluate", "--model", f("plain.txt"), "--data", good],
        ["evaluate", "--model", f("model.npz"), "--data", f("three_joints.npz"), "--json", out_json],
        ["evaluate", "--model", f("model.npz"), "--data", f("nan.npz"), "--json", out_json],
        ["evaluate", "--model", f("model.npz"), "--data", good, "--json", f("a_dir")],
        ["evaluate", "--model", f("newer.npz"), "--data", good],
        # verify
        ["verify", "--model", f("nope.npz")],
        ["verify", "--model", f("model.npz"), "--probe", "0"],
        ["verify", "--model", f("model.npz"), "--box", "limits"],
        ["verify", "--model", good],
        # control
        ["control", "--model", f("nope.npz"), "--data", good],
        ["control", "--model", "true", "--data", f("nope.npz")],
        ["control", "--model", "true", "--data", f("slow_rate.npz"), "--json", out_json],
        ["control", "--model", "true", "--data", f("three_joints.npz"), "--json", out_json],
        ["control", "--model", f("garbage.npz"), "--data", good],
        # reproduce
        ["reproduce", "--out", f("a_file")],
        ["reproduce", "--out", f("out/rep"), "--optimizer", "sgd"],
        ["reproduce", "--out", f("out/rep"), "--steps", "0"],
        ["reproduce", "--out", f("out/rep"), "--known-noise", "--holdout-noise"],
        ["reproduce", "--out", f("out/rep"), "--sparse-steps", "3"],
        ["reproduce", "--out", f("out/rep"), "--sparse", "--sparse-steps", "-1"],
        ["reproduce", "--out", f("out/rep"), "--jobs", "0"],
        ["reproduce", "--out", f("out/rep"), "--margin", "-1"],
        ["reproduce", "--out", f("out/rep"), "--margin", "nan"],
        ["reproduce", "--out", f("out/rep"), "--robot", "kuka"],
        ["reproduce", "--out", f("out/rep"), "--robot", f("missing.urdf")],
        ["fit", "--data", good, "--physics", "rigid-body", "--robot", f("missing.urdf"), "--out", out_model],
        ["reproduce", "--out", f("out/rep"), "--n-train", "0"],
        ["reproduce", "--out", f("out/rep"), "--subset", "0"],
        ["reproduce", "--out", f("out/rep"), "--omega", "nan"],
        ["control", "--model", "true", "--data", good, "--omega", "0"],
        ["control", "--model", "true", "--data", good, "--omega", "-3"],
        ["control", "--model", "true", "--data", good, "--robot", "kuka"],
        # no command, unknown command
        [],
        ["dance"],
    ]


@pytest.fixture(scope="module")
def fuzz_dir(files):
    """A small real model, and one whose header claims a newer format version."""
    from pdgp.models.gp_estimator import GPInverseDynamics

    model = GPInverseDynamics(kernel="lip", n_steps=0, progress=False).fit(_dataset(n=20), subset="all")
    model.save(files / "model.npz")
    _write_newer_version(files / "model.npz", files / "newer.npz")
    return files


def _write_newer_version(src: Path, dst: Path):
    import json

    with np.load(src, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays["header"].tobytes().decode("utf-8"))
    header["format_version"] = int(header["format_version"]) + 100
    arrays["header"] = np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8)
    np.savez(dst, **arrays)


def test_at_least_thirty_distinct_cases(tmp_path):
    assert len(_cases(tmp_path)) >= 30


def _listing(root: Path):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("index", range(len(_cases(Path("/x")))))
def test_malformed_input_gives_one_clean_line(fuzz_dir, capfd, index):
    argv = _cases(fuzz_dir)[index]
    before = _listing(fuzz_dir)
    code = main(argv)
    captured = capfd.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert code == 2, (argv, code, captured.err)
    assert len(lines) == 1, (argv, captured.err)
    assert "Traceback" not in captured.err and "Traceback" not in captured.out
    assert "error" in lines[0]
    assert _listing(fuzz_dir) == before, (argv, set(_listing(fuzz_dir)) - set(before))


def test_real_process_stderr_is_one_line(fuzz_dir):
    """Through a real process too: no banner from PyBullet or JAX sneaks onto stderr."""
    proc = subprocess.run(
        [sys.executable, "-m", "pdgp.cli", "fit", "--data", str(fuzz_dir / "nan.npz"), "--out", str(fuzz_dir / "x.npz")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert len([x for x in proc.stderr.splitlines() if x.strip()]) == 1, proc.stderr
    assert not (fuzz_dir / "x.npz").exists()


def test_fit_takes_the_robots_margin(files, tmp_path):
    """`pdgp fit --robot R` constrains with R's inertia_margin; an explicit --margin wins."""
    from pdgp.models.loader import load_model

    data = str(files / "good.npz")
    for extra, expected in ((["--robot", "panda-pybullet"], 0.01), (["--robot", "panda-pybullet", "--margin", "0.002"], 0.002)):
        out = tmp_path / f"m{len(extra)}.npz"
        args = ["fit", "--data", data, "--steps", "1", "--subset", "20", "--constraints", "random:5", "--out", str(out)]
        assert main(args + extra) == 0
        assert load_model(out).constraints_["margin"] == expected


def test_constrain_on_a_saved_model_is_the_one_step_fit(files, tmp_path, capsys):
    """`pdgp fit` then `pdgp constrain` gives the model `pdgp fit --constraints` gives: the saved
    model round-trips bit for bit, so the solve sees the same problem; no refit happens."""
    from pdgp.models.loader import load_model

    data = str(files / "good.npz")
    fit = ["fit", "--data", data, "--steps", "1", "--subset", "20", "--seed", "4"]
    spec = ["--constraints", "random:5", "--margin", "0.002"]
    one, plain, two = (str(tmp_path / f"{k}.npz") for k in ("one", "plain", "two"))
    assert main(fit + spec + ["--out", one]) == 0
    assert main(fit + ["--out", plain]) == 0
    capsys.readouterr()
    assert main(["constrain", "--model", plain, "--seed", "4"] + spec + ["--out", two]) == 0
    assert "fit " not in capsys.readouterr().err  # no optimiser progress: nothing was refitted
    a, b, p = load_model(one), load_model(two), load_model(plain)
    np.testing.assert_array_equal(b.alpha_unconstrained_, p.alpha_unconstrained_)
    np.testing.assert_array_equal(b.subset_index_, p.subset_index_)
    np.testing.assert_array_equal(a.constraints_["q_points"], b.constraints_["q_points"])
    # one process's deterministic arithmetic on the same bits; 1e-10 leaves room for a BLAS
    # that splits its sums by thread count
    np.testing.assert_allclose(b.alpha_, a.alpha_, rtol=1e-10, atol=1e-10 * np.abs(a.alpha_).max())
    assert b.constraints_["margin"] == a.constraints_["margin"] == 0.002


def test_fit_adaptive_reports_its_probe(files, tmp_path, capsys):
    """`pdgp fit --constraints adaptive` passes its budget on and says whether the probe passed."""
    from pdgp.models.loader import load_model

    out = tmp_path / "adaptive.npz"
    args = ["fit", "--data", str(files / "good.npz"), "--steps", "1", "--subset", "20", "--constraints", "adaptive",
            "--adaptive-rounds", "2", "--probe", "500", "--out", str(out)]
    assert main(args) == 0
    report = load_model(out).constraints_["adaptive"]
    assert report["rounds"] <= 2 and report["probe_size"] <= 500
    verdict = "passed" if report["passed"] else f"did NOT pass (stopped: {report['stop_reason']})"
    assert f"adaptive placement {verdict} its probe: {report['rounds']} rounds" in capsys.readouterr().out


def test_fit_takes_the_optimizer(files, tmp_path):
    """`pdgp fit --optimizer adam --steps K` trains with Adam for K epochs (the default is L-BFGS)."""
    from pdgp.models.loader import load_model

    data = str(files / "good.npz")
    for extra, optimizer in (([], "lbfgs"), (["--optimizer", "adam"], "adam")):
        out = tmp_path / f"{optimizer}.npz"
        assert main(["fit", "--data", data, "--steps", "2", "--subset", "20", "--out", str(out), *extra]) == 0
        info = load_model(out).fit_info_
        assert info["optimizer"] == optimizer and info["requested_steps"] == 2
    # 20 samples in mini-batches of 100: one batch of 20 per epoch, so Adam took 2 steps
    assert load_model(tmp_path / "adam.npz").fit_info_["n_steps"] == 2


def test_fit_holdout_noise_refits_with_the_residual_std(files, tmp_path, capsys):
    """`pdgp fit --noise-std holdout`: the written model holds, on the same subset, the noise std
    that `holdout_noise_std` gives for a plain fit (the residual std outside the subset)."""
    from pdgp.data.dataset import load_dataset
    from pdgp.experiments.evaluation import holdout_noise_std
    from pdgp.models.loader import load_model

    data = str(files / "good.npz")
    common = ["fit", "--data", data, "--steps", "2", "--subset", "20"]
    assert main([*common, "--out", str(tmp_path / "plain.npz")]) == 0
    assert main([*common, "--noise-std", "holdout", "--out", str(tmp_path / "held.npz")]) == 0
    plain, held = load_model(tmp_path / "plain.npz"), load_model(tmp_path / "held.npz")
    expected = holdout_noise_std(plain, load_dataset(data))
    np.testing.assert_allclose(held.hyperparameters["noise_std"], expected, rtol=1e-12)
    np.testing.assert_array_equal(held.subset_index_, plain.subset_index_)
    assert "residual std outside the subset" in capsys.readouterr().out
    # with every sample in the fit there is nothing left to estimate the noise from
    assert main([*common[:-2], "--subset", "all", "--noise-std", "holdout", "--out", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()


def test_fit_places_constraints_within_the_robot_limits(files, tmp_path, capsys):
    """`--constraint-box limits --robot panda` draws the random constraint points over the Panda's
    joint limits (beyond the training range), and `verify` then probes that box."""
    from pdgp.models.loader import load_model
    from pdgp.physics.robot import load_robot

    out = tmp_path / "limits.npz"
    # (with 20 samples M̂ ⪰ 1e-3·I over the Panda's whole range is infeasible: the solve says so)
    assert main(["fit", "--data", str(files / "good.npz"), "--steps", "1", "--subset", "40", "--constraints",
                 "random:30", "--constraint-box", "limits", "--robot", "panda", "--out", str(out)]) == 0
    model, panda = load_model(out), load_robot("panda")
    q = np.asarray(model.constraints_["q_points"])
    assert np.all(q >= panda.lower) and np.all(q <= panda.upper)
    lo, hi = model.training_range()
    assert np.any((q < lo) | (q > hi))
    np.testing.assert_array_equal(model.constraints_["box"]["upper"], panda.upper)
    assert "constraints random:30 within panda's joint limits (sdp): converged" in capsys.readouterr().out
    assert main(["verify", "--model", str(out), "--probe", "500", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    np.testing.assert_array_equal(report["probe_box"]["lower"], panda.lower)
    assert report["constraint_points"] == 30
    assert main(["verify", "--model", str(out), "--probe", "500", "--box", "train", "--json"]) == 0
    np.testing.assert_array_equal(json.loads(capsys.readouterr().out)["probe_box"]["lower"], lo)
