# The nabrt image: the nabrt wheel (code, demo data, model weights) and its dependencies (CPU torch).
# Build from the repository root:
#   docker build -f compose/Dockerfile -t nabrt:latest .
FROM python:3.11-slim AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY nabrt ./nabrt
COPY common ./common
COPY brt_cache ./brt_cache
COPY services ./services
COPY data ./data
RUN pip wheel --no-cache-dir --no-deps -w /dist .

FROM python:3.11-slim
COPY --from=wheel /dist /dist
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu /dist/nabrt-*.whl \
    && rm -rf /dist
ENV NABRT_HOME=/var/lib/nabrt
ENTRYPOINT []
