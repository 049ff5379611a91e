# Inventory of the paper's fleet for `onboard-deploy` (docs/deploy.md). Robot id -> host; the router host;
# the time source. Addresses are examples (RFC 5737 documentation range): put your own.
ssh_user: jetson            # user with passwordless sudo on the robots (or root)
python: "3.11"              # the Python that uv installs (stock JetPack 4 has 3.6)
realtime: false             # true: SCHED_FIFO drop-in for the daemon (systemd/onboard-realtime.conf)
bridge: {vendor: "0403", product: "6001"}   # the STM32 boards' USB-UART bridge (FTDI FT232R)
systemd: 237                # the robots' systemd (JetPack 4); omit it to ask each host (systemctl --version)
router:
  host: 192.0.2.1           # ssh target of the edge server that runs onboard-router
  user: ubuntu
  address: 192.0.2.1        # what the robots dial; must be in the router certificate (--router-name)
  port: 7447
  arch: x86_64              # the default for the router; robots default to aarch64 (each may say arch:)
  systemd: 249              # Ubuntu 22.04; omit it to ask the host over ssh
time:
  source: 192.0.2.1         # the robots' chrony server (default: router.address)
  upstream: [pool.ntp.org]  # the router host's own upstream
  allow: [192.0.2.0/24]     # who may ask the router host for time
robots:
  0: {host: 192.0.2.10, bridge: {serial: A10K0000}}
  1: {host: 192.0.2.11, bridge: {serial: A10K0001}}
  2: {host: 192.0.2.12, bridge: {serial: A10K0002}}
  3: {host: 192.0.2.13, bridge: {uart: ttyTHS1}}   # wired to the Jetson's own UART (J41 pins 8/10)
