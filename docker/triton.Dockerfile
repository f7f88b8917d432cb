# Triton with the DISK models: NVIDIA's Triton image, torch and the disk package.
# Build from the repository root:  docker build -f docker/triton.Dockerfile -t disk-triton .
# 24.10 is Triton 2.51, the release the tests run (bundled by nvidia-pytriton 0.7.0); its Python is 3.10.
FROM nvcr.io/nvidia/tritonserver:24.10-py3

WORKDIR /opt/disk
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
# the CUDA build of torch for the GPU configuration (KIND_GPU, bf16 autocast): pip's default index
# holds it for Linux x86_64 (TORCH_INDEX: one of PyTorch's CUDA indexes instead); the build is checked
# to be a CUDA one. Then the package with its core dependencies only: Triton is the image's own
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=
RUN python3 -m pip install --no-cache-dir --upgrade pip \
 && python3 -m pip install --no-cache-dir ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} "torch==${TORCH_VERSION}" \
 && python3 -c "import sys, torch; sys.exit(0 if torch.version.cuda else 'torch is not a CUDA build')" \
 && python3 -m pip install --no-cache-dir .
COPY model_repository ./model_repository

ENV DISK_MODEL=tiny
EXPOSE 8000 8001 8002
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s \
  CMD ["python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v2/health/ready')"]
CMD ["tritonserver", "--model-repository=/opt/disk/model_repository", "--model-config-name=gpu", \
     "--allow-gpu-metrics=true", "--exit-timeout-secs=10"]
