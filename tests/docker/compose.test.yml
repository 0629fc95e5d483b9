# tests/docker/replicas.sh's additions to the reference deployment (deploy/docker-compose.yml,
# + docker-compose.local.yml where no registry is reachable): the fixture's tiny weights
# mounted read-only, offline, no detector, a short lease (the takeover the test waits for).
# MSG_TEST_FIXTURE: the fixture folder (../shared/fixtures/reference/41069025), resolved.
services:
  replica-1:
    environment:
      HF_HUB_OFFLINE: "1"
      MSG_DINOV2: /weights/dinov2-tiny
      MSG_AOMSG: /weights/aomsg-tiny/aomsg-tiny.pth
      MSG_DETECTOR: "off"
      MSG_LEASE_TTL: ${MSG_TEST_LEASE_TTL:-2s}
    volumes:
      - ${MSG_TEST_FIXTURE:?set MSG_TEST_FIXTURE}/dinov2-tiny:/weights/dinov2-tiny:ro
      - ${MSG_TEST_FIXTURE:?set MSG_TEST_FIXTURE}/aomsg-tiny:/weights/aomsg-tiny:ro
  replica-2:
    environment:
      HF_HUB_OFFLINE: "1"
      MSG_DINOV2: /weights/dinov2-tiny
      MSG_AOMSG: /weights/aomsg-tiny/aomsg-tiny.pth
      MSG_DETECTOR: "off"
      MSG_LEASE_TTL: ${MSG_TEST_LEASE_TTL:-2s}
    volumes:
      - ${MSG_TEST_FIXTURE:?set MSG_TEST_FIXTURE}/dinov2-tiny:/weights/dinov2-tiny:ro
      - ${MSG_TEST_FIXTURE:?set MSG_TEST_FIXTURE}/aomsg-tiny:/weights/aomsg-tiny:ro
