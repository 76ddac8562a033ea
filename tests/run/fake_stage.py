"""A stand-in for ``lssm`` in sweep tests (lssm_cli.run.sweep.PROGRAM = ("-", this file)):
``fit-model ... --out CKPT --set model.z_dim=N ...`` logs 3 records of ``val_recon`` (one per
``FAKE_STEP_S`` seconds, its pid in CKPT.pid while it runs, its parent's in CKPT.ppid) and
writes its values to CKPT;
``evaluate CKPT --json`` prints ``{"model": {"mse": {"5": (z_dim - 5)^2 + lr}}}``;
``--print-config --json`` prints the settings fit-model would use."""

import json
import os
import sys
import time
from pathlib import Path

args = sys.argv[1:]
name, rest = args[0], args[1:]
sets = dict(rest[i + 1].split("=", 1) for i, a in enumerate(rest) if a == "--set")
values = {k: json.loads(v) for k, v in sets.items()}
if "--print-config" in rest:
    print(json.dumps({"kind": "slds-dvbf", "preset": "small",
                      "model": {k.split(".")[1]: v for k, v in values.items() if k.startswith("model.")},
                      "train": {k.split(".")[1]: v for k, v in values.items() if k.startswith("train.")}}))
elif name == "fit-model":
    out = Path(rest[rest.index("--out") + 1])
    out.with_suffix(".pid").write_text(str(os.getpid()))
    out.with_suffix(".ppid").write_text(str(os.getppid()))
    loss = (values.get("model.z_dim", 5) - 5) ** 2 + values.get("train.lr", 0)
    for step in (1, 2, 3):
        time.sleep(float(os.environ.get("FAKE_STEP_S", "0.05")))
        with open(out.parent / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"step": step, "val_recon": loss * (4 - step)}) + "\n")
    out.write_text(json.dumps(values))
    out.with_suffix(".pid").unlink()
elif name == "evaluate":
    values = json.loads(Path(rest[0]).read_text())
    if values.get("model.z_dim") == 0:
        sys.stderr.write("error: z_dim 0 fails\n")
        sys.exit(1)
    print(json.dumps({"model": {"mse": {"5": (values.get("model.z_dim", 5) - 5) ** 2 + values.get("train.lr", 0)}}}))
