# The vpr service on CPU: docker build -t vpr . && docker run -p 8000:8000 -v $PWD/demo/index:/index vpr
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY vpr ./vpr
COPY service ./service
COPY training ./training
# --build-arg EXTRAS="[milvus]" for an index on Milvus (VPR_MILVUS_URI, VPR_MILVUS_TOKEN at run time)
ARG EXTRAS=""
RUN pip install --no-cache-dir ".${EXTRAS}" && useradd --create-home vpr
USER vpr
# limits of the service (see service/config.py); the index is mounted at /index
ENV VPR_INDEX=/index \
    VPR_MAX_UPLOAD_BYTES=20971520 \
    VPR_MAX_PIXELS=40000000 \
    VPR_MAX_CONCURRENCY=2 \
    VPR_MAX_QUEUE=64 \
    VPR_REQUEST_TIMEOUT_S=30
EXPOSE 8000
HEALTHCHECK CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["sh", "-c", "vpr serve \"$VPR_INDEX\" --host 0.0.0.0 --port 8000"]
