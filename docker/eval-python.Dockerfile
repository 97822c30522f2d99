# The Python evaluator (python -m rlattack_client.eval) with the real Safety Gymnasium, for the
# sharded Kubernetes Job in deploy/k8s/eval-python. It talks to an rlattack service over HTTP.
#
#   docker build -f docker/eval-python.Dockerfile -t rlattack-eval-python .   (from the repository root)
#
# safety-gymnasium 1.0.0 imports only on Python ≤ 3.10 and pins a pygame that does not build
# without SDL, so it is installed without its dependencies and the ones it needs are pinned here
# (the recipe of clients/racecar/real/README.md).
FROM python:3.10-slim-bookworm
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
RUN pip install --no-deps safety-gymnasium==1.0.0 gymnasium-robotics==1.2.2 \
    && pip install gymnasium==0.28.1 mujoco==2.3.3 numpy==1.23.5 xmltodict==1.0.6 pyyaml==6.0.5 \
        imageio==2.38.0 jinja2==3.1.6 pettingzoo==1.23.1 glfw==2.11.1 \
    && groupadd --system --gid 10001 rlattack \
    && useradd --system --uid 10001 --gid 10001 --home-dir /app --shell /usr/sbin/nologin rlattack
WORKDIR /app
COPY clients/python/ /app/clients/python/
RUN pip install --no-deps /app/clients/python
USER 10001:10001
ENTRYPOINT ["python", "-m", "rlattack_client.eval"]
