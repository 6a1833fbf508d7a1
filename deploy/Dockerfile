# mltfarm: one image for the api, scheduler, merger and workers (the command picks the role).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md* ./
COPY mltfarm ./mltfarm
COPY services ./services
COPY worker ./worker
COPY api ./api
COPY examples ./examples
RUN pip install .
RUN useradd --create-home --uid 10001 farm && mkdir -p /data && chown farm /data
# The render kernels are compiled into the image once, so that no container compiles them
# at start; the folder stays writable because numba recompiles for a CPU it has not seen
# (the bits are the same on every CPU: no fastmath, see services/render/jit.py).
ENV MLTFARM_NUMBA_CACHE_DIR=/opt/mltfarm/numba
RUN mkdir -p /opt/mltfarm/numba && chown farm /opt/mltfarm/numba
USER farm
RUN python -c "from mltfarm.services.render import kernel; print(kernel.warm_up().describe())"
ENV MLTFARM_STORAGE_DIR=/data
ENTRYPOINT ["mltfarm"]
CMD ["--help"]
