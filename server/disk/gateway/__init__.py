"""The HTTP gateway (FastAPI): streaming rollouts over SSE / NDJSON from the embedded engine or Triton."""
