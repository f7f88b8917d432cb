# Triton with the DISK models: NVIDIA's Triton image, torch and the disk package.
# Build from the repository root:  docker build -f docker/triton.Dockerfile -t disk-triton .
FROM nvcr.io/nvidia/tritonserver:24.10-py3

WORKDIR /opt/disk
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY model_repository ./model_repository
# a CUDA build of torch for the GPU configuration (KIND_GPU, bf16 autocast)
RUN pip install --no-cache-dir torch==2.13.0 && pip install --no-cache-dir -e .

ENV DISK_MODEL=tiny
EXPOSE 8000 8001 8002
CMD ["tritonserver", "--model-repository=/opt/disk/model_repository", "--model-config-name=gpu", \
     "--allow-gpu-metrics=true", "--exit-timeout-secs=10"]
