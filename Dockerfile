# One Dockerfile, three targets (docker-compose.yml builds them):
#   web     builds the viewer bundle and copies Swagger UI for /docs (service/web -> service/web/dist)
#   api     `python -m service`: base dependencies and CoACD for uploads ([mesh]), no torch or
#           MuJoCo (design.md 2)
#   worker  `python -m sim_worker --workers N` and `python -m training worker`: + [sim,train]
# Every process needs only HGG_DATABASE_URL (design.md 10); nothing is kept in the container.

# ---- the viewer bundle -------------------------------------------------------------------
FROM node:20-slim AS web
WORKDIR /web
COPY service/web/package.json service/web/package-lock.json ./
# No install scripts, as `make web`: esbuild's binary ships in its optional dependency, and
# swagger-ui-dist's telemetry dependency (@scarf/scarf) only phones home in one.
RUN npm ci --ignore-scripts --no-audit --no-fund
COPY service/web/ ./
RUN npm run build

# ---- shared base -------------------------------------------------------------------------
FROM python:3.11-slim AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN useradd --create-home --uid 10001 hgg
WORKDIR /app
# Source and data the processes read at run time: the bundled assets (demo objects, their
# primitives and labelled trials: a refined retrain's critic reads them) and the committed
# decoders. Editable installs keep `assets/` beside the code.
COPY pyproject.toml constraints.txt README.md ./
COPY grasp/ grasp/
COPY db/ db/
COPY service/ service/
COPY training/ training/
COPY sim_worker/ sim_worker/
COPY assets/ assets/
COPY models_onnx/ models_onnx/

# ---- the API -----------------------------------------------------------------------------
FROM base AS api
# [mesh]: an upload's convex decomposition is made here, in the API (CoACD, design.md 5).
RUN pip install -c constraints.txt -e '.[mesh]' && rm -rf service/web/node_modules
COPY --from=web /web/dist/ service/web/dist/
USER hgg
# Bound to all interfaces, so the service refuses to start without API tokens
# (`python -m service token create --role admin`, once, against the same database).
ENV HGG_HOST=0.0.0.0 HGG_PORT=8000
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
CMD ["python", "-m", "service"]

# ---- simulation workers and the trainer --------------------------------------------------
FROM base AS worker
# torch is pinned to the CPU build (the wheel index keeps the image small); the rest of the
# [train] and [sim] extras come from PyPI.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && pip install -c constraints.txt -e '.[train,sim]'
# MuJoCo renders offscreen through EGL (MUJOCO_GL=egl, set by the workers): without these
# `import mujoco` fails ("'NoneType' object has no attribute 'eglQueryString'") and no trial
# runs. The same packages `make system-deps` installs, with what they recommend (Mesa's
# software renderer, for `trial --render` on a machine without a GPU).
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y libegl1 libegl-mesa0 libgl1 \
    && rm -rf /var/lib/apt/lists/*
USER hgg
# Workers hold no port: healthy means the database answers at the models' schema.
HEALTHCHECK --interval=30s --timeout=20s --start-period=60s --retries=3 \
    CMD ["python", "-m", "db.migrate", "check"]
# SIGTERM: each pool worker finishes its trial, writes it, releases the rest of its claim.
STOPSIGNAL SIGTERM
CMD ["python", "-m", "sim_worker"]
