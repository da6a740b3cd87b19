"""`dygenc perceive` against real servers: the packaged SmolLM2 behind llama.cpp's OpenAI-compatible
server for the happy path, and a local HTTP server that fails in chosen ways for the failure modes."""

import json
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import yaml
from conftest import write_project_params

from dygenc.cli import main
from dygenc.data.episodes import iter_episode_records, parse_episode
from dygenc.model.llm import packaged_gguf

CAPTIONS = [
    "A man is standing in front of the fridge and holding a red cup.",
    "The man opens the fridge while holding the red cup.",
    "The man puts the red cup on the table.",
    "The man sits on a chair next to the table.",
]
QUESTION = {"question": "What did the person open?", "answer": "the fridge", "type": "Interaction"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def llama_server(tmp_path_factory):
    """llama-cpp-python's server on the packaged SmolLM2 GGUF (text only), on a free port."""
    port = free_port()
    log = tmp_path_factory.mktemp("llama") / "server.log"
    with log.open("w") as handle:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "llama_cpp.server",
                "--model",
                str(packaged_gguf()),
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--n_ctx",
                "2048",
            ],
            stdout=handle,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                pytest.fail(f"llama.cpp server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/models", timeout=2) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"llama.cpp server not ready after 120 s:\n{log.read_text()[-3000:]}")
            time.sleep(0.5)
        yield f"http://127.0.0.1:{port}/v1"
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def write_params(path: Path, base_url: str, cache: Path, **perceive) -> Path:
    endpoint = {"base_url": base_url, "model": "SmolLM2-135M-Instruct"}
    values = {"vlm": dict(endpoint), "llm": dict(endpoint), "cache_dir": str(cache), **perceive}
    return write_project_params(path, {"perceive": values})


def write_captions(path: Path, captions=CAPTIONS) -> Path:
    path.write_text("".join(json.dumps({"t": float(i), "caption": c}) + "\n" for i, c in enumerate(captions)))
    return path


def provenance_of(out: Path) -> dict:
    return json.loads(out.with_name(out.name.removesuffix(".jsonl") + ".provenance.json").read_text())


def test_method2_turns_captions_into_an_episode_that_answer_accepts_and_a_rerun_costs_nothing(llama_server, tmp_path):
    params = write_params(tmp_path / "params.yaml", llama_server, tmp_path / "cache", method="caption_llm")
    captions = write_captions(tmp_path / "kitchen.captions.jsonl")
    questions = tmp_path / "questions.jsonl"
    questions.write_text(json.dumps(QUESTION) + "\n")
    out = tmp_path / "kitchen.jsonl"
    assert (
        main(["--params", str(params), "perceive", str(captions), "--out", str(out), "--questions", str(questions)])
        == 0
    )

    [(episode, where)] = list(iter_episode_records(out))
    episode_id, frames, asked = parse_episode(episode, where)  # what `dygenc answer` runs on each line
    assert episode_id == "kitchen" and asked[0].question == QUESTION["question"] and frames
    times = [f["t"] for f in episode["frames"]]
    assert set(times) <= {0.0, 1.0, 2.0, 3.0} and times == sorted(times)
    for frame in episode["frames"]:
        people = [n for n in frame["nodes"] if n["label"] == "person"]
        assert people == [{"id": "p", "label": "person"}]  # the person is one node
        objects = [n["label"] for n in frame["nodes"] if n["id"] != "p"]
        assert len(objects) == len(set(objects))  # one node per distinct object
        for label in objects + [e["label"] for e in frame["edges"]]:
            assert label == label.lower().strip() and label
            assert label.split()[0] not in ("a", "an", "the") and len(label.split()) <= 4
        assert all(e["source"] == "p" for e in frame["edges"])
        assert len(objects) <= 2 * len(frame["edges"])

    prov = provenance_of(out)
    assert prov["structured_output"]["llm"]["used"] == "json_object"  # llama-cpp-python refuses json_schema
    assert "json_schema" in prov["structured_output"]["llm"]["refused"]
    record = prov["episodes"][0]
    assert [f["caption"] for f in record["frames"]] == CAPTIONS
    assert all(f["raw_output"] and f["status"] in ("ok", "no_triplets") for f in record["frames"])
    assert record["frames_written"] == len(episode["frames"])
    first_requests = prov["totals"]["requests"]["llm"]
    assert first_requests >= len(CAPTIONS) and prov["totals"]["cache_hits"]["llm"] == 0

    assert (
        main(["--params", str(params), "perceive", str(captions), "--out", str(out), "--questions", str(questions)])
        == 0
    )
    again = provenance_of(out)["totals"]
    assert again["requests"] == {"llm": 0} and again["cache_hits"]["llm"] == len(CAPTIONS)
    assert list(iter_episode_records(out))[0][0] == episode


def test_method3_sends_the_image_and_schema_and_a_text_only_model_gives_a_clear_error(llama_server, tmp_path, capsys):
    video = write_video(tmp_path / "robot.mp4", seconds=2.0, fps=5)
    params = write_params(tmp_path / "params.yaml", llama_server, tmp_path / "cache", method="vlm")
    out = tmp_path / "robot.jsonl"
    assert main(["--params", str(params), "perceive", str(video), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "perceive.vlm" in err and "refused a request with an image" in err and "takes no images" in err
    assert "can only concatenate str" in err  # llama.cpp's own message for image parts to a text-only model
    assert not out.exists()


def write_video(path: Path, seconds: float, fps: int, size=(64, 48)) -> Path:
    """A synthetic video whose frame i is a flat grey of level 8 * i (PyAV, mpeg4)."""
    import av
    import numpy as np

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        for i in range(int(seconds * fps)):
            image = np.full((size[1], size[0], 3), (8 * i) % 256, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.mark.parametrize(
    ("interval", "expected"),
    [
        (1.0, [0.0, 1.0, 2.0, 3.0]),
        (0.5, [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5]),
        (
            0.25,
            [0.0, 0.3, 0.5, 0.8, 1.0, 1.3, 1.5, 1.8, 2.0, 2.3, 2.5, 2.8, 3.0, 3.3, 3.5, 3.8],
        ),  # first frame at or after
    ],
)
def test_video_key_frames_are_one_per_interval_at_the_frames_own_times(tmp_path, interval, expected):
    import io

    from PIL import Image

    from dygenc.perception.sources import video_keyframes

    video = write_video(tmp_path / "v.mp4", seconds=3.9, fps=10)
    frames = video_keyframes(video, interval, max_side=32)
    assert [f.t for f in frames] == pytest.approx(expected)
    with Image.open(io.BytesIO(frames[0].image)) as image:
        assert image.format == "JPEG" and max(image.size) == 32  # shrunk to image_max_side
    levels = [Image.open(io.BytesIO(f.image)).convert("L").getpixel((5, 5)) for f in frames[:3]]
    assert levels == sorted(levels) and levels[0] < levels[-1]  # the frames at those times, not the first ones


class FailingServer:
    """A real local chat-completions server that fails in a chosen way; counts requests per path.

    ``mode(request_body, n)`` for the n-th chat request returns ("json", status, body, headers),
    ("close",) to drop the connection, or ("sleep", seconds) before a valid answer.
    """

    def __init__(self, mode):
        self.mode = mode
        self.requests = 0
        self.lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with server.lock:
                    server.requests += 1
                    n = server.requests
                action = server.mode(body, n)
                if action[0] == "close":
                    self.close_connection = True
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                if action[0] == "sleep":
                    time.sleep(action[1])
                    action = ("json", 200, completion('{"triplets": []}'), {})
                _, status, payload, headers = action
                data = payload.encode() if isinstance(payload, str) else json.dumps(payload).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for k, v in headers.items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def completion(content: str) -> dict:
    return {
        "id": "c",
        "object": "chat.completion",
        "created": 0,
        "model": "m",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
    }


GOOD = completion('{"triplets": [{"subject": "person", "relation": "holding", "object": "the Red Cup"}]}')


def run_failing(tmp_path, mode, captions=CAPTIONS[:2], **perceive):
    server = FailingServer(mode)
    with server as url:
        settings = {"method": "caption_llm", "retries": 2, "backoff_s": 0.01, "timeout_s": 2.0, **perceive}
        params = write_params(tmp_path / "params.yaml", url, tmp_path / "cache", **settings)
        out = tmp_path / "out.jsonl"
        rc = main(
            [
                "--params",
                str(params),
                "perceive",
                str(write_captions(tmp_path / "c.jsonl", captions)),
                "--out",
                str(out),
            ]
        )
    return rc, out, server


def test_a_server_that_is_down_stops_the_run_after_the_retries(tmp_path, capsys):
    rc, out, server = run_failing(tmp_path, lambda body, n: ("close",))
    assert rc == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "not reachable" in err and "connection failed" in err and "after 3 attempts" in err
    assert server.requests == 3  # one request and two retries, then the run stops: no frame is sent


def test_overload_is_retried_with_back_off_and_the_run_completes(tmp_path):
    def mode(body, n):
        if n <= 2:
            return ("json", 503, {"error": {"message": "overloaded"}}, {"Retry-After": "0"})
        return ("json", 200, GOOD, {})

    rc, out, server = run_failing(tmp_path, mode)
    assert rc == 0
    totals = provenance_of(out)["totals"]
    assert totals["request_retries"]["llm"] == 2 and totals["ok"] == 2
    frame = json.loads(out.read_text())["frames"][0]
    assert [n["label"] for n in frame["nodes"]] == ["person", "red cup"]  # normalized: lower case, no article


def test_garbage_is_retried_once_then_recorded_as_an_empty_graph_and_counted(tmp_path):
    def mode(body, n):
        text = body["messages"][-1]["content"]
        if "puts" in text:  # one frame's answers are never valid JSON; the others are
            return ("json", 200, completion("sure! here are some triplets: cup, table"), {})
        return ("json", 200, GOOD, {})

    rc, out, server = run_failing(tmp_path, mode, captions=CAPTIONS[:3])
    assert rc == 0
    prov = provenance_of(out)
    frames = prov["episodes"][0]["frames"]
    assert [f["status"] for f in frames] == ["ok", "ok", "invalid_output"]
    assert frames[2]["raw_output"].startswith("sure!") and "also after one retry" in frames[2]["error"]
    assert prov["totals"]["invalid_output"] == 1 and prov["totals"]["invalid_output_retries"] == 1
    assert len(json.loads(out.read_text())["frames"]) == 2
    # the failure was not cached: a rerun asks for that frame again, and only for it
    before = server.requests
    rc, out, server = run_failing(tmp_path, mode, captions=CAPTIONS[:3])
    assert rc == 0 and provenance_of(out)["totals"]["cache_hits"]["llm"] == 2
    assert server.requests == 1 + 2  # the format check, then the invalid frame twice
    assert before == 1 + 2 + 2


def test_an_answer_that_is_not_a_chat_completion_fails_the_frame_not_the_video(tmp_path):
    def mode(body, n):
        if "opens" in body["messages"][-1]["content"]:
            return ("json", 200, "<html>502 bad gateway</html>", {})
        return ("json", 200, GOOD, {})

    rc, out, server = run_failing(tmp_path, mode)
    assert rc == 0
    frames = provenance_of(out)["episodes"][0]["frames"]
    assert [f["status"] for f in frames] == ["ok", "request_failed"]
    assert "after 3 attempts" in frames[1]["error"]


def test_a_slow_server_times_out_and_is_retried(tmp_path):
    rc, out, server = run_failing(
        tmp_path, lambda body, n: ("sleep", 1.0) if n > 1 else ("json", 200, GOOD, {}), timeout_s=0.3, retries=1
    )
    assert rc == 2  # every frame timed out: nothing to write
    frames = provenance_of(out)["episodes"][0]["frames"]
    assert {f["status"] for f in frames} == {"request_failed"}
    assert "no answer within perceive.timeout_s=0.3 s" in frames[0]["error"]


def test_a_missing_or_refused_api_key_is_a_clear_error(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DYGENC_TEST_MISSING_KEY", raising=False)
    endpoint = {"base_url": "http://127.0.0.1:9/v1", "model": "m", "api_key_env": "DYGENC_TEST_MISSING_KEY"}
    params = write_params(tmp_path / "params.yaml", "http://127.0.0.1:9/v1", tmp_path / "cache")
    values = yaml.safe_load(params.read_text())
    values["perceive"]["llm"] = endpoint
    params.write_text(yaml.safe_dump(values))
    captions = write_captions(tmp_path / "c.jsonl")
    assert main(["--params", str(params), "perceive", str(captions), "--out", str(tmp_path / "o.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "DYGENC_TEST_MISSING_KEY, which is not set" in err and "never read from a file" in err

    rc, out, server = run_failing(tmp_path, lambda body, n: ("json", 401, {"error": {"message": "bad key"}}, {}))
    assert rc == 2 and "refused the API key (HTTP 401: bad key)" in capsys.readouterr().err
    assert server.requests == 1
