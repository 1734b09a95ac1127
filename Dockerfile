# One image for every cotrack SITL service (see docker-compose.yml): the package installed the way the
# README installs it (`pip install .`), run as an unprivileged user.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin cotrack

# Only what the package build needs (pyproject.toml names README.md as the long description).
WORKDIR /tmp/cotrack-src
COPY pyproject.toml README.md ./
COPY cotrack/ cotrack/
COPY sim_bridge/ sim_bridge/
COPY uav_agent/ uav_agent/
COPY gcs/ gcs/
COPY missions/ missions/
RUN pip install . && rm -rf /tmp/cotrack-src

USER cotrack
WORKDIR /home/cotrack
# Generate the MAVLink dialect (common.xml + cotrack.xml) into the user's cache once, at build time, and
# import it so its bytecode is cached too: otherwise every container would generate and compile it
# (~1.8 MB of Python) at start. `out/` is the gcs's output folder (a named volume in docker-compose.yml
# starts as a copy of it, owned by this user).
RUN mkdir -p out \
    && python -m cotrack.mavlink.dialect \
    && python -c "from cotrack.mavlink.dialect import load_dialect; load_dialect()"

CMD ["cotrack", "--help"]
