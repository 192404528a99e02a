# syntax=docker/dockerfile:1
# The drarl service image: one image for every role (`drarl serve --role ingest|reasoner|...`);
# docker/compose.yaml runs it next to the official zenoh router image.
#
#   docker build -f docker/Dockerfile -t drarl:local .        (from the repository root)
#
# The build context is the repository root; docker/Dockerfile.dockerignore (BuildKit reads
# <Dockerfile>.dockerignore) keeps it to what the image needs: no data/, runs/, .venv, secrets.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch FIRST, from the PyTorch CPU index: the project pins torch==2.13.0, and from PyPI that pin
# would pull the CUDA build (several GB of GPU libraries the service never uses). With the CPU
# wheel (2.13.0+cpu, which satisfies ==2.13.0) already installed, `pip install .` keeps it.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /opt/drarl
# The package metadata and sources first, the configs last: a config edit does not reinstall.
COPY pyproject.toml README.md ./
COPY drarl_sumo ./drarl_sumo
COPY sumo_nets ./sumo_nets
# The shipped SUMO nets live next to the package in the repository (drarl_sumo/nets.py looks in
# <package>/../sumo_nets) and are not package data: link them where the installed package looks,
# or the ingest role refuses every upload ("unknown net"). The last line checks it.
RUN pip install . \
    && site="$(python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
    && ln -s /opt/drarl/sumo_nets "$site/sumo_nets" \
    && python -c "from drarl_sumo import nets; assert nets.known_nets(), 'no SUMO nets'; print(nets.known_nets())"
COPY services ./services

# A dedicated, unprivileged user; /var/lib/drarl is the case store. No VOLUME here (every
# reasoner replica would get an anonymous volume it never uses): compose mounts the named volume
# on the ingest container only, and a new named volume takes this folder's owner.
RUN useradd --system --uid 10001 --user-group --home-dir /var/lib/drarl --shell /usr/sbin/nologin drarl \
    && mkdir -p /var/lib/drarl \
    && chown drarl:drarl /var/lib/drarl
USER drarl

# drarl serve stops cleanly on SIGTERM (docker stop's default signal) and exits 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["drarl"]
# A reasoner on zenoh's defaults; compose passes --config services/drarl.toml (the router's
# address, the data folder). Credentials: DRARL_ZENOH_USER / DRARL_ZENOH_PASSWORD (env_file).
CMD ["serve", "--role", "reasoner"]
