# The nabrt image: the package and its dependencies (CPU torch). Build from the repository root:
#   docker build -f compose/Dockerfile -t nabrt:latest .
FROM python:3.11-slim
WORKDIR /opt/nabrt
COPY pyproject.toml README.md ./
COPY common ./common
COPY brt_cache ./brt_cache
COPY services ./services
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu .
ENV NABRT_HOME=/var/lib/nabrt
ENTRYPOINT []
