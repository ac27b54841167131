"""A benchmark stand-in for the suite's tests: prints a table and writes its JSON; or fails, writes a file that
is not JSON, or starts a child and hangs, as told."""

import json
import subprocess
import sys
import time

if __name__ == "__main__":
    out, mode = sys.argv[1], sys.argv[2]
    print("progress line\nrow   value\nfirst 1.5", flush=True)
    if mode == "fail":
        sys.exit("the benchmark broke")
    if mode == "hang":  # a child of its own that must go with it on a timeout: it writes its pid, then sleeps
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
        open(out + ".child", "w").write(str(child.pid))
        time.sleep(600)
    open(out, "w").write("{not json" if mode == "badjson" else json.dumps({"value": 1.5}))
    print(f"wrote {out}")
