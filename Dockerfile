# fcpd in a container: `fcpd --simulate` by default.
#   docker build -t fcpd .
#   docker run --rm fcpd                      # tune the simulated printer (virtual time)
#   docker run --rm fcpd --simulate --json    # any fcpd arguments
#   docker run --rm -v fcpd-state:/home/fcpd/state fcpd   # keep runs and trials
# A real printer: mount the config, pass the serial devices through, publish the status
# endpoint on the host's loopback only (set [status] host = "0.0.0.0" in the mounted config:
# inside the container that is the container's own interface):
#   docker run -d --name fcpd --restart on-failure \
#     --device /dev/ttyUSB0 --group-add "$(getent group dialout | cut -d: -f3)" \
#     --cap-add SYS_NICE --ulimit rtprio=60 \
#     -v /etc/fcpd:/etc/fcpd:ro -v fcpd-state:/home/fcpd/state \
#     -p 127.0.0.1:8767:8767 fcpd run --config /etc/fcpd/fcpd.toml
# After a fault: docker exec fcpd fcpd rearm (it reads the re-arm cookie in the volume).
# (--network host instead of -p when the PLC's ADS route must see the host's own address.)
# systemd's watchdog does not reach into a container; docs/safety.md says what covers it.

FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY fcpd ./fcpd
COPY configs ./configs
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
# A fixed, unprivileged user; its state directory is the only writable place needed.
RUN useradd --system --create-home --uid 10001 fcpd
COPY --from=build /wheels /wheels
# Versions are pinned by the wheels built above, from pyproject.toml's ranges. The state
# directory is made here, owned by the user: a named volume copies the image directory's
# ownership, where one mounted on a path the image lacks is root's, and the store could
# not be written.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels \
    && mkdir -p /home/fcpd/state && chown 10001:10001 /home/fcpd/state
USER 10001
ENV XDG_STATE_HOME=/home/fcpd/state \
    PYTHONUNBUFFERED=1
VOLUME ["/home/fcpd/state"]
EXPOSE 8767
ENTRYPOINT ["fcpd"]
CMD ["--simulate"]
