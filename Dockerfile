# fcpd in a container: `fcpd --simulate` by default.
#   docker build -t fcpd .
#   docker run --rm fcpd                      # tune the simulated printer (virtual time)
#   docker run --rm fcpd --simulate --json    # any fcpd arguments
#   docker run --rm -v fcpd-state:/home/fcpd/state fcpd   # keep runs and trials
# Real hardware (`fcpd run --config ...`, with --device /dev/ttyUSB0) comes with the
# hardware-link and production issues; see README.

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
# Versions are pinned by the wheels built above, from pyproject.toml's ranges.
# hadolint ignore=DL3013
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
USER 10001
ENV XDG_STATE_HOME=/home/fcpd/state \
    PYTHONUNBUFFERED=1
VOLUME ["/home/fcpd/state"]
ENTRYPOINT ["fcpd"]
CMD ["--simulate"]
