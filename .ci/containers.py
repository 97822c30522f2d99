#!/usr/bin/env python3
"""The command lines the containers run, run here: CI has no container engine and no cluster.

- docker/Dockerfile: its ENTRYPOINT with its ENV; docker/compose.yaml: the same with the
  service's environment on top; deploy/k8s/deployment.yaml: the init container's copy, then the
  server container's args and env. Each server must answer /ready and, on SIGTERM, stop with
  status 0.
- deploy/k8s/eval: every shard of the Job's shell command, then the merge Job's, against the
  Deployment's server, with the work shrunk (--episodes 1, --seeds 1: the command as written is
  hours) so it takes seconds; the merged report must name every task of the run.
- deploy/k8s/eval-python likewise (also --max-steps 50), where RLATTACK_SG_PYTHON names a Python
  with Safety Gymnasium (the image's; .ci/run's Python 3.10 venv): `python` is that one, and
  the client package is clients/python.

The containers' paths are mapped to temporary folders (/app/policies to the repository's
policies/), `rlattack` the Service to 127.0.0.1, and `rlattack` / `racecar` are the binaries
cargo built. Usage: containers.py REPO (run by .ci/run with a Python that has PyYAML).
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

import yaml

REPO = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else ".")
BIN = os.path.join(REPO, "target", "release")
WORK = tempfile.mkdtemp(prefix="rlattack-containers-")
PORT = 8080  # what every container listens on; the Service and the Jobs use it too
# Container paths and names, and what they are here.
MAPPED = {
    "/app/policies": os.path.join(REPO, "policies"),
    "/policies": os.path.join(WORK, "policies"),
    "/etc/rlattack": os.path.join(WORK, "secret"),
    "/results": os.path.join(WORK, "results"),
    "http://rlattack:8080": f"http://127.0.0.1:{PORT}",
}


def mapped(text):
    # One pass, longest first (/app/policies is not /policies), each at the start of a word
    # or after `=`, so a replacement is never mapped again.
    keys = "|".join(re.escape(k) for k in sorted(MAPPED, key=len, reverse=True))
    return re.sub(r"(?:^|(?<=[\s=\"']))(" + keys + r")(?=[/\s\"']|$)", lambda m: MAPPED[m.group(1)], text)


def env_of(extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("RLATTACK_")}
    env["PATH"] = BIN + os.pathsep + env.get("PATH", "")
    env.update({k: mapped(str(v)) for k, v in extra.items()})
    return env


def serve(what, args, env):
    """Starts `rlattack serve ARGS` and waits for its /ready (the caller stops it); fails loudly."""
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{PORT}/", timeout=2)
        sys.exit(f"{what}: port {PORT} already answers; another server would be checked instead")
    except urllib.error.HTTPError:
        sys.exit(f"{what}: port {PORT} already answers; another server would be checked instead")
    except OSError:
        pass
    log = open(os.path.join(WORK, "server.log"), "w+")
    proc = subprocess.Popen([os.path.join(BIN, "rlattack"), "serve", *args], env=env, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{PORT}/ready", timeout=2) as r:
                if r.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.time() > deadline:
            log.seek(0)
            sys.exit(f"{what}: the server did not become ready (status {proc.poll()}):\n{log.read()}")
        time.sleep(0.2)
    return proc, log


def stop(what, proc, log):
    proc.send_signal(signal.SIGTERM)
    try:
        code = proc.wait(timeout=90)
    except subprocess.TimeoutExpired:
        proc.kill()
        sys.exit(f"{what}: still running 90 s after SIGTERM")
    if code != 0:
        log.seek(0)
        sys.exit(f"{what}: exited {code} after SIGTERM:\n{log.read()}")
    print(f"{what}: ready, and stopped on SIGTERM with status 0")


def dockerfile_env(path):
    """The ENV of the Dockerfile's last stage, and its ENTRYPOINT."""
    text = open(path).read().replace("\\\n", " ")
    last = text[text.rindex("\nFROM "):]
    env, entry = {}, None
    for line in last.splitlines():
        if line.startswith("ENV "):
            env.update(dict(re.findall(r'(\w+)=("[^"]*"|\S+)', line[4:])))
        if line.startswith("ENTRYPOINT "):
            entry = json.loads(line[len("ENTRYPOINT "):])
    return {k: v.strip('"') for k, v in env.items()}, entry


def run_jobs(folder, names, extra_env=None, extra_flags=""):
    """The folder's Indexed Job, every shard (work shrunk), then its merge Job as written; the
    merged report must name each of `names`. Results go to a fresh /results."""
    shutil.rmtree(MAPPED["/results"])
    os.makedirs(MAPPED["/results"])
    extra_env = extra_env or {}
    job = yaml.safe_load(open(os.path.join(REPO, folder, "eval-job.yaml")))
    shards = job["spec"]["completions"]
    shard = job["spec"]["template"]["spec"]["containers"][0]
    assert f'"$SHARD/{shards}"' in " ".join(shard["args"]), f"{folder}: the Job's completions and the N of its --shard differ"
    script = re.sub(r"--seeds \d+", "--seeds 1", re.sub(r"--episodes \d+", extra_flags + "--episodes 1", mapped(" ".join(shard["args"]))))
    for i in range(shards):
        r = subprocess.run([*shard["command"], script], env={**env_of({"SHARD": str(i)}), **extra_env}, capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            sys.exit(f"{folder}/eval-job.yaml shard {i}: status {r.returncode}\n{r.stderr[-3000:]}")
    merge = yaml.safe_load(open(os.path.join(REPO, folder, "merge-job.yaml")))["spec"]["template"]["spec"]["containers"][0]
    r = subprocess.run([*merge["command"], mapped(" ".join(merge["args"]))], env={**env_of({}), **extra_env}, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        sys.exit(f"{folder}/merge-job.yaml: status {r.returncode}\n{r.stderr[-3000:]}")
    report = open(os.path.join(MAPPED["/results"], "report.md")).read().lower()
    json.load(open(os.path.join(MAPPED["/results"], "report.json")))
    for name in names:
        assert name in report, f"{folder}: the merged report names no {name}"
    print(f"{folder}: {shards} shards and the merge ran (report.md, report.json)")


def main():
    for d in ("policies", "secret", "results"):
        os.makedirs(os.path.join(WORK, d))
    with open(os.path.join(WORK, "secret", "api-key"), "w") as f:
        f.write("ci-container-key\n")

    image_env, entry = dockerfile_env(os.path.join(REPO, "docker", "Dockerfile"))
    assert entry == ["rlattack", "serve"], f"the image's ENTRYPOINT is {entry}"
    stop("docker/Dockerfile (ENTRYPOINT, ENV)", *serve("docker/Dockerfile", [], env_of(image_env)))

    compose = yaml.safe_load(open(os.path.join(REPO, "docker", "compose.yaml")))["services"]["rlattack"]
    stop("docker/compose.yaml", *serve("docker/compose.yaml", [], env_of({**image_env, **compose.get("environment", {})})))

    pod = next(d for d in yaml.safe_load_all(open(os.path.join(REPO, "deploy", "k8s", "deployment.yaml"))) if d["kind"] == "Deployment")["spec"]["template"]["spec"]
    for init in pod.get("initContainers", []):
        subprocess.run([mapped(c) for c in init["command"]], check=True, env=env_of({}))
    assert os.listdir(MAPPED["/policies"]), "the init container copied no policy"
    server = next(c for c in pod["containers"] if c["name"] == "rlattack")
    env = env_of({**image_env, **{e["name"]: e["value"] for e in server.get("env", []) if "value" in e}})
    proc, log = serve("deploy/k8s/deployment.yaml", [mapped(a) for a in server["args"]], env)

    run_jobs("deploy/k8s/eval", {"goal", "circle", "button"})
    sg_python = os.environ.get("RLATTACK_SG_PYTHON")
    if sg_python:
        # `python` in the Jobs' commands is the image's: its venv's bin first on PATH.
        bindir = os.path.dirname(sg_python)
        assert os.path.basename(shutil.which("python", path=bindir) or "") == "python", f"{bindir} has no `python`"
        extra = {"PATH": bindir + os.pathsep + BIN + os.pathsep + os.environ.get("PATH", ""), "PYTHONPATH": os.path.join(REPO, "clients", "python")}
        run_jobs("deploy/k8s/eval-python", {"safetyracecarcircle1-v0"}, extra, "--max-steps 50 ")
    else:
        print("deploy/k8s/eval-python: no RLATTACK_SG_PYTHON (a Python with Safety Gymnasium), not run")
    stop("deploy/k8s/deployment.yaml (init copy, args, env)", proc, log)
    shutil.rmtree(WORK)


if __name__ == "__main__":
    main()
