"""Compares two sweep stores job by job: the same runs must have produced the same weights, the same
datasets and traces, and the same metrics (timings aside). Used by benches/bit_identity.sh.

Usage: python3 benches/identity/compare.py BASELINE_STORE CANDIDATE_STORE [--log-changed STAGE ...]

A job is matched by run index and stage (the store's index.jsonl). Per matched job:
  *.safetensors, *.mcap   byte for byte (checkpoints included, wherever the baseline has them);
  summary.json            numbers equal after dropping timing keys (seconds, *_per_s, ...);
                          a baseline metrics.json counts as its summary.json;
  config.toml             equal as TOML, except keys only the candidate has (a key added with its
                          old behaviour as the value, `#[since]`: listed as a note);
  metrics.jsonl           line by line, timing keys dropped, except for stages named by
                          --log-changed (a deliberate change of the log's format, printed);
  job.json                upstream equal, section equal but for keys only the candidate has (the
                          job id then is equal too).
Files only the candidate has are listed as added. Exits 1 on any difference.
"""

import argparse
import json
import sys
import tomllib
from pathlib import Path

TIMING = ("seconds", "per_s", "started_unix", "host", "threads", "attempt")


def untimed(v):
    if isinstance(v, dict):
        return {k: untimed(x) for k, x in v.items() if not any(t in k for t in TIMING)}
    if isinstance(v, list):
        return [untimed(x) for x in v]
    return v


def index(store):
    rows = [json.loads(l) for l in (store / "index.jsonl").read_text().splitlines() if l]
    out = {}
    for r in rows:
        for k, v in r.items():
            if k.endswith(":job"):
                out[(r["run"], k[: -len(":job")])] = v
    return out


def without_added(old, new, path=""):
    """`new` without the keys of its tables that `old` lacks, and the dotted names of those."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return new, []
    kept, added = {}, []
    for k, v in new.items():
        if k not in old:
            added.append(path + k)
            continue
        kept[k], more = without_added(old[k], v, path + k + ".")
        added += more
    return kept, added


def summary(job):
    for name in ("summary.json", "metrics.json"):
        if (job / name).exists():
            return untimed(json.loads((job / name).read_text()))
    return None


def compare_job(old, new, stage, log_changed, problems, notes):
    def bad(what):
        problems.append(f"{stage} {old.name} vs {new.name}: {what}")

    for f in sorted(old.rglob("*")):
        rel = f.relative_to(old)
        g = new / rel
        if f.suffix in (".safetensors", ".mcap"):
            if not g.exists():
                bad(f"{rel} missing")
            elif f.read_bytes() != g.read_bytes():
                bad(f"{rel} differs")
        elif rel.name == "config.toml":
            if not g.exists():
                bad(f"{rel} missing")
                continue
            a = tomllib.loads(f.read_text())
            b, added = without_added(a, tomllib.loads(g.read_text()))
            if a != b:
                bad(f"{rel} differs")
            if added:
                notes.append(f"{stage}: {rel} adds keys {', '.join(added)}")
        elif rel.name == "metrics.jsonl":
            if stage in log_changed:
                notes.append(f"{stage}: {rel} not compared (its format changed on purpose)")
                continue
            a = [untimed(json.loads(l)) for l in f.read_text().splitlines() if l]
            b = [untimed(json.loads(l)) for l in g.read_text().splitlines() if l] if g.exists() else None
            if a != b:
                bad(f"{rel} differs")
    if summary(old) != summary(new):
        bad("summary differs:\n  old " + json.dumps(summary(old))[:600] + "\n  new " + json.dumps(summary(new))[:600])
    jo, jn = (json.loads((d / "job.json").read_text()) for d in (old, new))
    if jo.get("upstream") != jn.get("upstream"):
        bad("job.json upstream differs")
    section, _ = without_added(jo.get("section"), jn.get("section"))
    if jo.get("section") != section:
        bad("job.json section differs")
    added = sorted(str(g.relative_to(new)) for g in new.rglob("*") if g.is_file() and not (old / g.relative_to(new)).exists())
    added = [a for a in added if a not in ("summary.json", "metrics.json")]
    if added:
        notes.append(f"{stage}: new files {', '.join(added[:8])}{' …' if len(added) > 8 else ''}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    p.add_argument("--log-changed", nargs="*", default=[])
    a = p.parse_args()
    io, inew = index(a.old), index(a.new)
    problems, notes, jobs = [], [], set()
    if set(io) != set(inew):
        problems.append(f"different runs/stages: {sorted(set(io) ^ set(inew))}")
    for key in sorted(set(io) & set(inew)):
        if (io[key], inew[key]) in jobs:
            continue
        jobs.add((io[key], inew[key]))
        compare_job(a.old / "jobs" / io[key], a.new / "jobs" / inew[key], key[1], a.log_changed, problems, notes)
    same_ids = sum(o == n for o, n in jobs)
    print(f"{a.old.name}: {len(jobs)} jobs compared, {same_ids} with the same id")
    for n in sorted(set(notes)):
        print("  note:", n)
    for pr in problems:
        print("  DIFFERENT:", pr)
    print("  bit-identical" if not problems else f"  {len(problems)} differences")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
