#!/usr/bin/env bash
# A regular install from a wheel, used from an empty folder with no repository file in reach (issue 14):
# a tiny training on the built-in demo, a tiny labelling with an offline random OWLv2, and the clear error for a
# dataset that is not there. Offline through the environment of this script only.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# With a venv given (CI passes its own .venv, which already holds torch), the wheel replaces the editable install
# there: a second venv would be another 6.5 GB of torch, and CI's disk ran out on it (stop 31). Without one, a fresh venv.
if [ $# -ge 1 ]; then
  venv=$(cd "$1" && pwd) && install=(--no-deps --force-reinstall)
else
  venv="$work/venv" && python3 -m venv "$venv" && install=()
fi
py="$venv/bin/python"
"$venv/bin/pip" wheel -q --no-deps -w "$work/dist" "$repo"
"$venv/bin/pip" install -q "${install[@]}" "$work"/dist/*.whl
mkdir "$work/empty" && cd "$work/empty"
export YOLO_CONFIG_DIR="$work/cfg" YOLO_OFFLINE=1 YOLO_AUTOINSTALL=0 ULTRALYTICS_SKIP_REQUIREMENTS_CHECKS=1 HF_HUB_OFFLINE=1
export MPLCONFIGDIR="$work/mpl" XDG_CACHE_HOME="$work/cache"  # nothing under the user's ~/.config or ~/.cache
"$py" - <<'PY'
import yolov5_coteach, pathlib
assert "site-packages" in yolov5_coteach.__file__, yolov5_coteach.__file__  # the wheel, not the checkout
PY
"$venv/bin/train-coteach" --data demo.yaml --cfg yolov5n.yaml --epochs 1 --imgsz 64 --batch-size 32 \
  --device cpu --workers 0 --no-plots --set fraction=0.25
for f in best.pt best_g.pt last.pt; do test -f "runs/coteach/exp/weights/$f"; done
# The demo goes to Ultralytics' datasets_dir: ./datasets here, or the parent of a git checkout holding the venv (CI's
# .venv sits in the clone, so Ultralytics picks the clone's parent); never into site-packages.
ds=$("$py" -c "from ultralytics.utils import SETTINGS; print(SETTINGS['datasets_dir'])")
case "$ds" in *site-packages*) echo "demo dataset dir inside site-packages: $ds"; exit 1;; esac
test -n "$(find "$ds/coteach_demo/demo/images/train" -name "*.jpg" -print -quit)"
"$py" - <<'PY'
# the Python API as a user would call it: Ultralytics' own train() with our trainer, by config names
from ultralytics import YOLO
from yolov5_coteach import CoTeachTrainer

m = YOLO("yolov5n.yaml")
m.train(trainer=CoTeachTrainer, data="demo.yaml", epochs=1, imgsz=64, batch=32, device="cpu", workers=0,
        plots=False, fraction=0.25, noise_rate=0.3, name="api")
assert m.trainer.best_g.is_file() and "metrics_g/mAP50(B)" in m.trainer.metrics
PY
"$py" -c "from yolov5_coteach.owl_offline import save_random_owlv2; save_random_owlv2('owl', image_size=64, tiny=True)"
"$venv/bin/label-owlv2" --source "$ds/coteach_demo/demo/images/val" --names car,person,sign --model owl \
  --out labelled --device cpu --workers 0 --batch-size 8
test -f labelled/data.yaml && test -d labelled/labels/train
if out=$("$venv/bin/train-coteach" --data kitti.yaml --epochs 1 --device cpu 2>&1); then
  echo "train-coteach --data kitti.yaml should fail offline without the dataset"; exit 1
fi
tail -n 8 <<<"$out"
# here-strings, not `echo | grep -q`: grep -q exits at the first match and, under pipefail, echo's SIGPIPE (141) fails CI
grep -q "KITTI is not at" <<<"$out" && ! grep -q "Traceback" <<<"$out"
echo "wheel smoke test passed"
