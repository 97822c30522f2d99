# hadolint settings for docker/Dockerfile (CI: .ci/run).
ignored:
  # Pinning Debian package versions in a slim image breaks the build whenever the archive moves
  # on; the base image tag pins the release instead.
  - DL3008
failure-threshold: info
