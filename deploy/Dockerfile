# One Dockerfile for every ESTHER service image.
#
#   ./dev wheelhouse                       # on the host: every wheel into ./wheels (works offline after)
#   docker build -f deploy/Dockerfile --build-arg PACKAGES="esther-fusion" -t esther-fusion .
#
# BASE defaults to the ordinary python:3.11-slim; any Debian-like image with python3.11 and venv
# works (CI builds one with mmdebstrap; a Jetson uses an arm64 image, see deploy/README.md).
# PACKAGES selects what the image carries, so a camera rig's image has no arm code.
ARG BASE=python:3.11-slim

FROM ${BASE} AS install
ARG PACKAGES=esther-shared
COPY wheels /wheels
# The fusion's numba kernels are compiled here, into a cache of the image's own: numba reads no
# cache it cannot write, and a service compiling at start-up would wait ~10 s for its first fix.
ENV NUMBA_CACHE_DIR=/opt/esther/numba-cache
RUN python3 -m venv /opt/esther \
 && /opt/esther/bin/pip install --no-cache-dir --no-index --find-links /wheels ${PACKAGES} \
 && find /opt/esther -name '__pycache__' -prune -exec rm -rf {} + \
 && mkdir -p "$NUMBA_CACHE_DIR" \
 && if /opt/esther/bin/python -c "import esther_fusion" 2>/dev/null; then \
      /opt/esther/bin/python -c "from esther_fusion.tracker import warm_up; warm_up()"; fi

FROM ${BASE}
COPY --from=install /opt/esther /opt/esther
# A fixed unprivileged user (no useradd needed in minimal bases); dialout for the base's serial port,
# video for the cameras.
RUN echo 'esther:x:10001:10001::/home/esther:/usr/sbin/nologin' >> /etc/passwd \
 && echo 'esther:x:10001:' >> /etc/group \
 && mkdir -p /home/esther /data && chown 10001:10001 /home/esther /data \
 && chown -R 10001:10001 /opt/esther/numba-cache
ENV PATH=/opt/esther/bin:$PATH \
    NUMBA_CACHE_DIR=/opt/esther/numba-cache \
    PYTHONUNBUFFERED=1 \
    ESTHER_CONNECT=tcp/127.0.0.1:7447 \
    ESTHER_SERVICE=router \
    ESTHER_INSTANCE=0
USER 10001:10001
WORKDIR /home/esther
# Healthy while the service's liveliness token is on the bus (the router holds one too).
HEALTHCHECK --interval=10s --timeout=20s --start-period=60s --retries=5 \
  CMD ["sh", "-c", "exec python -m esther_shared.probe alive \"$ESTHER_SERVICE/$ESTHER_INSTANCE\" --connect \"$ESTHER_CONNECT\" --timeout-s 8"]
CMD ["python", "-m", "esther_shared.probe", "router", "--listen", "tcp/0.0.0.0:7447"]
