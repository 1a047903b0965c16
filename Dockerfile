# CPU image: installs gce with the README's own `make` targets and runs the test suite.
#   docker build -t gce .                      # CPU torch from PyTorch's CPU wheel index
#   docker run --rm gce                        # make test
#   docker run --rm -v $PWD/runs:/app/runs gce make demo
# CUDA: pass a CUDA torch wheel index, e.g.
#   docker build --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124 -t gce:cuda .
ARG PYTHON_VERSION=3.11
FROM python:${PYTHON_VERSION}-slim

ARG TORCH=torch
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

RUN apt-get update \
    && apt-get install -y --no-install-recommends make gcc g++ \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY . .
ENV WANDB_MODE=disabled
RUN make install VENV=/opt/venv TORCH="${TORCH}" TORCH_INDEX="${TORCH_INDEX}"
ENV PATH=/opt/venv/bin:$PATH
CMD ["make", "test", "VENV=/opt/venv"]
