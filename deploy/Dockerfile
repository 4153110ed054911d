# BREATH-VL navigator image: the library, its CLI and Mesa's offscreen OpenGL.
# Built by docker-compose.yml; the services of issue "deployable stack" add their
# entry points to this same image.
FROM python:3.11-slim-bookworm

RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY breathvl ./breathvl
RUN pip install --no-cache-dir . \
 && pip install --no-cache-dir --no-deps "pyrender==0.1.45"

ENV PYOPENGL_PLATFORM=egl
RUN useradd --create-home breathvl
USER breathvl
ENTRYPOINT ["breathvl"]
CMD ["--help"]
