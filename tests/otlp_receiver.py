"""An OTLP/HTTP trace receiver on a free loopback port (``POST /v1/traces``, protobuf), as a
collector would be: what Triton's OpenTelemetry trace mode and the orchestrator export."""

import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from redis_server import free_port


def _value(v: dict):
    return next(iter(v.values()), None) if v else None


def spans_of_json(body: bytes) -> list[dict]:
    """OTLP/JSON (ids in hex, as OpenTelemetry's C++ exporter sends them) as plain span dicts."""
    import json

    out = []
    for rs in json.loads(body).get("resourceSpans", []):
        service = next((_value(a["value"]) for a in rs.get("resource", {}).get("attributes", [])
                        if a["key"] == "service.name"), "")
        for ss in rs.get("scopeSpans", []):
            for sp in ss.get("spans", []):
                out.append({"service": service, "name": sp["name"], "trace_id": sp["traceId"].lower(),
                            "span_id": sp["spanId"].lower(), "parent_span_id": sp.get("parentSpanId", "").lower(),
                            "attributes": {a["key"]: _value(a["value"]) for a in sp.get("attributes", [])}})
    return out


def spans_of_protobuf(body: bytes) -> list[dict]:
    from google.protobuf.json_format import MessageToDict
    from opentelemetry.proto.collector.trace.v1.trace_service_pb2 import ExportTraceServiceRequest

    out = []
    for rs in ExportTraceServiceRequest.FromString(body).resource_spans:
        service = next((a.value.string_value for a in rs.resource.attributes if a.key == "service.name"), "")
        for ss in rs.scope_spans:
            for sp in ss.spans:
                attrs = {a.key: _value(MessageToDict(a.value)) for a in sp.attributes}
                out.append({"service": service, "name": sp.name, "trace_id": sp.trace_id.hex(), "span_id": sp.span_id.hex(),
                            "parent_span_id": sp.parent_span_id.hex(), "attributes": attrs})
    return out


class OtlpReceiver:
    def __init__(self):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.spans = []  # every span received, as a dict (spans_of_json)
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive, as exporters expect (every answer has a length)

            def do_POST(self):
                body = self.rfile.read(int(self.headers.get("content-length", 0)))
                ok = self.path == "/v1/traces"
                if ok:
                    got = (spans_of_json(body) if "json" in self.headers.get("content-type", "")
                           else spans_of_protobuf(body))
                    with receiver.lock:
                        receiver.spans.extend(got)
                self.send_response(200 if ok else 404)
                self.send_header("content-type", "application/json")
                self.send_header("content-length", "2")
                self.end_headers()
                self.wfile.write(b"{}")

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", self.port), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def received(self):
        with self.lock:
            return list(self.spans)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()
