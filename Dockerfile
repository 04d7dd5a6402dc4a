# The vpr service on CPU: docker build -t vpr . && docker run -p 8000:8000 -v $PWD/demo/index:/index vpr
# the base image: the official Python one by default; any image with python3 (3.11+) and pip on PATH
# works (the tests build from a local Debian bookworm image: tests/test_dockerfile.py)
ARG BASE=python:3.11-slim
FROM ${BASE}
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vpr ./vpr
COPY service ./service
COPY training ./training
# --build-arg EXTRAS="[milvus]" for an index on Milvus (VPR_MILVUS_URI, VPR_MILVUS_TOKEN at run time)
ARG EXTRAS=""
RUN pip install --no-cache-dir ".${EXTRAS}" && useradd --create-home vpr
USER vpr
# the index is mounted at /index; the service's limits keep their defaults (service/config.py) unless
# given at run time: docker run -e VPR_MAX_CONCURRENCY=4 -e VPR_API_TOKEN=... vpr
ENV VPR_INDEX=/index
EXPOSE 8000
HEALTHCHECK CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["sh", "-c", "vpr serve \"$VPR_INDEX\" --host 0.0.0.0 --port 8000"]
