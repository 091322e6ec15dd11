"""A scripted OpenAI-compatible chat endpoint on 127.0.0.1 for the VLM code paths (fixture `stub` in conftest)."""

import contextlib
import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class StubChat(BaseHTTPRequestHandler):
    """Answers /chat/completions from a queue of scripted replies: text, an HTTP status, or a delay."""

    replies: list = []
    requests: list = []

    def do_POST(self):  # noqa: N802 (http.server API)
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        StubChat.requests.append({"body": body, "auth": self.headers.get("Authorization")})
        reply = StubChat.replies.pop(0)
        if isinstance(reply, int):
            self.send_response(reply)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            self.wfile.write(b'{"error": {"message": "boom"}}')
            return
        if isinstance(reply, float):
            time.sleep(reply)
            reply = "too late"
        payload = {"id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
                   "choices": [{"index": 0, "finish_reason": "stop",
                                "message": {"role": "assistant", "content": reply}}]}
        data = json.dumps(payload).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        with contextlib.suppress(BrokenPipeError):  # the client gave up (the timeout case)
            self.wfile.write(data)

    def log_message(self, *args):
        pass


@contextlib.contextmanager
def serve() -> Iterator[str]:
    """Start the stub; yields its base_url (with /v1, as OpenAI clients expect)."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), StubChat)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    StubChat.replies, StubChat.requests = [], []
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    finally:
        server.shutdown()
        server.server_close()
