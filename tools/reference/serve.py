"""The --serve protocol of the benchmark scripts (bench_pytorch.py, bench_onnx.py,
train_bench_pytorch.py): the script stays loaded and answers requests on stdin, one JSON line
each, so that `memseg bench` / `bench-train` can alternate their own work with the script's.

  after the warm-up:  {"ready": true, ...what the script runs...}
  "run N [W]"      -> {"times_ms": [N timed runs]}, after W untimed ones (default 0)
  "done" or EOF    -> the script's last line (its peak memory), then exit
"""
import json
import resource
import sys


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def serve(timed, ready, last):
    """Answers requests until "done": `timed(n)` runs n times and returns their times in ms,
    `ready` describes the side, `last()` gives the final line."""
    print(json.dumps(dict(ready=True, **ready)), flush=True)
    for line in sys.stdin:
        words = line.split()
        if words[:1] == ["run"] and len(words) in (2, 3):
            timed(int(words[2]) if len(words) == 3 else 0)
            print(json.dumps(dict(times_ms=timed(int(words[1])))), flush=True)
        elif words[:1] == ["done"]:
            break
        else:
            print(json.dumps(dict(error=f"unknown request {line.strip()!r}")), flush=True)
    print(json.dumps(last()), flush=True)
