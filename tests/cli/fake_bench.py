"""A benchmark stand-in for the suite's tests: prints a table and writes its JSON, or fails when told to."""

import json
import sys

if __name__ == "__main__":
    out, mode = sys.argv[1], sys.argv[2]
    print("progress line\nrow   value\nfirst 1.5")
    if mode == "fail":
        sys.exit("the benchmark broke")
    json.dump({"value": 1.5}, open(out, "w"))
    print(f"wrote {out}")
