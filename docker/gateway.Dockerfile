# The DISK-Serve HTTP gateway (embedded engine on CPU, or the Triton backend with DISK_TRITON_URLS).
# Build from the repository root:  docker build -f docker/gateway.Dockerfile -t disk-gateway .
FROM python:3.11-slim

WORKDIR /opt/disk
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
# the CPU build of torch first (PyTorch's CPU index), so that the package's torch range pulls no CUDA build
ARG TORCH_VERSION=2.13.0
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==${TORCH_VERSION}" \
 && pip install --no-cache-dir ".[gateway,video]" \
 && useradd --create-home --uid 10001 disk

USER disk
ENV DISK_HOST=0.0.0.0 DISK_PORT=8080
EXPOSE 8080
HEALTHCHECK --interval=10s --timeout=3s \
  CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz')"]
CMD ["disk", "serve"]
