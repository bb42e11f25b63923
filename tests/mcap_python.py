"""A tubedock recording read by the Python `mcap` reader (PyPI `mcap`), not by tubedock.

Run by tests/run.sh inside a venv: starts `tubedock serve` (the binary given as argv[1]) in a
fresh folder, runs one move job, stops the server with SIGTERM, then opens the closed MCAP file
with mcap.reader.make_reader: lists the schemas from the summary, decodes every message as
JSON, and checks that the Foxglove and tubedock schemas and topics are there and that the
summary's statistics agree with the messages read. Then a second server is killed with
SIGKILL mid-move and its file (no summary) is read linearly with NonSeekingReader up to where
it ends.
"""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import Counter
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader


def request(method, url, token, body=None):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("Authorization", f"Bearer {token}")
    req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read())


def run_server(binary, folder, *extra):
    proc = subprocess.Popen(
        [binary, "serve", "--addr", "127.0.0.1:0", "--db", str(folder / "tubedock.db"),
         "--sim-speed", "20", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    token = base = None
    deadline = time.time() + 60
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if "keep it safe): " in line:
            token = line.split("keep it safe): ")[1].strip()
        if "serving on http://" in line:
            base = "http://" + line.split("serving on http://")[1].split("/")[0]
            break
    if token is None or base is None:
        proc.kill()
        sys.exit("tubedock serve did not print its token and address")
    return proc, base, token


def main():
    binary = sys.argv[1]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        proc, base, token = run_server(binary, folder)
        try:
            job = request("POST", f"{base}/api/v1/jobs", token,
                          {"kind": "move", "params": {"joints_deg": [10, -30, 60, 0, 60, 0]}})
            for _ in range(600):
                state = request("GET", f"{base}/api/v1/jobs/{job['id']}", token)["state"]
                if state not in ("queued", "running"):
                    break
                time.sleep(0.05)
            assert state == "succeeded", state
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
        files = sorted((folder / "recordings").glob("*.mcap"))
        assert len(files) == 1, files
        with open(files[0], "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None, "a closed recording has a summary"
            schemas = sorted({s.name for s in summary.schemas.values()})
            print("schemas:", ", ".join(schemas))
            per_topic = Counter()
            for schema, channel, message in reader.iter_messages():
                assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
                json.loads(message.data)
                per_topic[channel.topic] += 1
            print("messages per topic:", dict(sorted(per_topic.items())))
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}
            attachments = [a.name for a in reader.iter_attachments()]
        for name in ("foxglove.FrameTransform", "foxglove.Log", "tubedock.joint_state",
                     "tubedock.job_event", "tubedock.trajectory"):
            assert name in schemas, (name, schemas)
        assert per_topic["/tubedock/joint_state"] > 0
        # Per joint state the arm's seven links in their parents, plus the four fixed frames.
        assert per_topic["/tf"] == 7 * per_topic["/tubedock/joint_state"] + 4, per_topic
        assert "arm.urdf" in attachments, attachments
        assert summary.statistics.message_count == sum(per_topic.values())
        assert metadata["tubedock"]["scenario"] == "builtin:mockup", metadata
        print(f"ok: {files[0].name} read by the Python mcap reader "
              f"({sum(per_topic.values())} messages, {len(schemas)} schemas)")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        # Chunks every 100 ms, so the kill lands well after the move's first chunks.
        proc, base, token = run_server(binary, folder, "--record-chunk-ms", "100")
        try:
            request("POST", f"{base}/api/v1/jobs", token,
                    {"kind": "move", "params": {"joints_deg": [40, -30, 60, 0, 60, 0]}})
            time.sleep(1.5)
        finally:
            proc.kill()  # SIGKILL: no summary, no footer
            proc.wait(timeout=30)
        (killed,) = (folder / "recordings").glob("*.mcap")
        per_topic = Counter()
        with open(killed, "rb") as f:
            try:
                for _, channel, message in NonSeekingReader(f).iter_messages(
                        log_time_order=False):
                    json.loads(message.data)
                    per_topic[channel.topic] += 1
            except EndOfFile:
                pass  # where the killed server stopped writing
        assert per_topic["/tubedock/joint_state"] > 0, per_topic
        print(f"ok: {killed.name} (killed, no summary) read linearly: "
              f"{sum(per_topic.values())} messages")


if __name__ == "__main__":
    main()
