"""Fault drills: a run killed with SIGKILL mid-epoch, or while writing a checkpoint, resumes with both models."""

import csv
import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.slow

SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    from yolov5_coteach import trainer as tm
    from yolov5_coteach.trainer import CoTeachTrainer

    data, project, where, resume = sys.argv[1:5]

    def kill():
        os.kill(os.getpid(), signal.SIGKILL)

    if where == "write":  # die after the temporary file is written, before it replaces last.pt (2nd save)
        real, calls = os.replace, []
        def replace(src, dst):
            if str(dst).endswith("last.pt"):
                calls.append(dst)
                if len(calls) == 2:
                    kill()
            return real(src, dst)
        tm.os.replace = replace
    ov = {"resume": resume} if resume != "-" else dict(
        model="yolov5n.yaml", data=data, epochs=3, imgsz=64, batch=8, device="cpu", workers=0, plots=False,
        project=project, name="run", exist_ok=True, noise_rate=0.3, pretrained=False, val=True)
    t = CoTeachTrainer(overrides=ov)
    if where == "batch":  # die in the middle of the 2nd epoch
        t.add_callback("on_train_batch_end", lambda tr: kill() if tr.epoch == 1 else None)
    t.train()
    """
)


def _run(tmp_path, data, where, resume="-"):
    return subprocess.run([sys.executable, "-c", SCRIPT, str(data), str(tmp_path), where, resume],
                          capture_output=True, text=True, env=dict(os.environ), timeout=300)


@pytest.mark.parametrize("where", ["batch", "write"])
def test_sigkill_then_resume(tiny_demo, tmp_path, where):
    import torch

    r = _run(tmp_path, tiny_demo, where)
    assert r.returncode == -9, r.stderr[-2000:]  # killed, not a clean exit
    w = tmp_path / "run" / "weights"
    ck = torch.load(w / "last.pt", map_location="cpu", weights_only=False)  # never half written
    assert ck["epoch"] == 0 and ck["ema_g"] is not None  # epoch 1's checkpoint, both models
    r = _run(tmp_path, tiny_demo, "none", str(w / "last.pt"))
    assert r.returncode == 0, r.stderr[-3000:]
    rows = list(csv.DictReader(open(tmp_path / "run" / "results.csv")))
    assert [int(float(x["epoch"])) for x in rows] == [1, 2, 3]
    for f in ("best.pt", "last.pt", "best_g.pt", "last_g.pt"):
        assert (w / f).is_file(), f
    assert not [p.name for p in w.iterdir() if ".tmp" in p.name]  # a killed write's temp file is cleaned up
