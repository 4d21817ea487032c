# CLARE-like static partition configuration: KR260 layout of the paper's rover
# case study (paper.tex, "Second case study", "Hardware and on-board software"):
# an AMD Kria KR260 (Zynq UltraScale+: four Cortex-A53, two Cortex-R5, 4 GiB),
# two Linux VMs with exclusively assigned CPUs and memory; Eth0 (LiDAR) and
# USB0 (USB2CAN to the motors) in the Safe VM, Eth1 (wireless/internet) and
# USB1 (camera) in the Rich VM; Safe2Rich / Rich2Safe are CLARE-Middleware CABs.
# The paper does not give the CPU and RAM split of this layout: two CPUs each,
# 1 GiB (safe) and 2 GiB (rich) are our choice.  uart0 carries telemetry and the
# operator acknowledgement that ends a Z3 safety stop.
# Validate offline with:  simplex-hil validate config/rover.yaml
#
# Run:  simplex-hil run config/rover.yaml --scenario config/scenarios/rover.yaml

platform:
  name: kr260
  cpus:
    - {id: 0, kind: cortex-a53}
    - {id: 1, kind: cortex-a53}
    - {id: 2, kind: cortex-a53}
    - {id: 3, kind: cortex-a53}
  unavailable_cpus:
    - {id: r5-0, kind: cortex-r5f, reason: "R5 pair not used by the hypervisor"}
    - {id: r5-1, kind: cortex-r5f, reason: "R5 pair not used by the hypervisor"}
  ram: 4GiB
  devices:                    # the FPGA is not used in this case study: no PL block
    eth0: {kind: ethernet, safety: true}        # Velodyne VLP-16 LiDAR
    eth1: {kind: ethernet, safety: false}       # wireless / internet: the rich VM's Zenoh session
    usb0: {kind: usb-can, safety: true}         # USB2CAN to the AgileX motor controller
    usb1: {kind: usb-camera, safety: false}     # Logitech camera (QR code at the end of the corridor)
    uart0: {kind: uart, safety: true}           # telemetry, operator commands

vms:
  safe_vm:                    # minimal Linux, no internet: LiDAR pre-processing, safety monitor, actuation
    criticality: high
    cpus: [0, 1]
    ram: 1GiB
    devices: [eth0, usb0, uart0]
    scheduling: {policy: fifo, priority: 80}
    entry_point: safe_vm.apps.rover:make
    application:               # validated by safe_vm/apps/rover.py (RoverSafeParams)
      control_period_ms: 100   # all rover nodes run at the LiDAR's 10 Hz
      offset_ms: 22            # phase against the VLP-16 sweep: every bin at most 35 ms old when read
      answer_timeout_ms: 50    # wait for the actor's answer, then stop the rover
      zones: &zones            # safe_vm/rover/zones.py; thresholds from the braking distance (see there)
        front_m: [3.5, 2.2, 1.0]      # Z1, Z2, Z3 on the 0 deg ray
        lateral_m: [1.3, 1.1, 0.5]    # on the -45 / +45 deg rays
        corner_m: [3.5, 2.2, 0.8]     # predicted front-corner paths
        caps_mps: [1.5, 1.0]          # Z1, Z2 speed caps (paper)
        omega_caps_radps: [1.0, 1.0]
        path_check: true              # beyond the paper: the command's swept footprint vs the 1 deg sector scan
        path_margin_m: 0.05           # clearance the swept footprint keeps from every point
        memory_m: 1.5                 # remember points this near that the lowest laser no longer sees
      lidar: {sensor_height_m: 0.35, scan_sector_deg: 1.0}
    supervision:
      heartbeat_ms: 100
      timeout_ms: 1000
      on_failure: halt        # a safe-VM failure stops the motors and ends the run
  rich_vm:                    # stock Linux: neural actor, QR reader, the only internet-facing VM
    criticality: low
    cpus: [2, 3]
    ram: 2GiB
    devices: [eth1, usb1]
    scheduling: {policy: other, nice: 0}
    entry_point: rich_vm.apps.rover:make
    application:               # validated by rich_vm/apps/rover.py
      controller: actor        # the DDPG actor 3-100-100-2 (simplex-hil train rover)
      weights: rich_vm/rover/weights/rover_actor.npz
    supervision:
      heartbeat_ms: 100
      timeout_ms: 1000
      on_failure: restart
      trusted_image:
        root: ..              # relative to this file's directory: the project root
        files:                # re-hash after an intended change: simplex-hil image hash config/rover.yaml --vm rich_vm --write
          - {path: rich_vm/__init__.py, sha256: "b8aaf9389b30ad726f870ec73ccc3fc3cfaa27e82338a91679ead673fea1d0d4"}
          - {path: rich_vm/apps/__init__.py, sha256: "d6bbacc932054b3fb25108a77a845d99341a0514175efab83b39cb7cd975b8d6"}
          - {path: rich_vm/apps/rover.py, sha256: "2c2ac9a59623be3c6931c644ab11028f699056a6893f232e06b3500cc0d2508c"}
          - {path: rich_vm/faults.py, sha256: "bad03054f753df759e438e0b43e1b649e66c069e8480b4832ff06a6cc7cda042"}
          - {path: rich_vm/rover/__init__.py, sha256: "0e3fddb639799960d874dff255f96bef31cf9f9e133f442cb09eb9e648118b6d"}
          - {path: rich_vm/rover/actor.py, sha256: "488ea3749e7083242a4a3843f7ca2926f22f4c1e2e8154b89bd18b22b7bebaf1"}
          - {path: rich_vm/rover/qr.py, sha256: "70150ef424051d5a62c0f9b37b7c9e2902846cc3536a41ee58039f9d4e26d111"}
          - {path: rich_vm/rover/weights/rover_actor.npz, sha256: "3f0e29701b58ccdb1f46d94ce5c8e138d29e3c36be34683319878c5b58677da3"}

world:
  entry_point: plants.rover.world:make
  params: {corridor: paper, lidar_height_m: 0.35, zones: *zones}   # zones: ground-truth time per zone

channels:                     # CLARE-Middleware CABs: non-blocking, readers get the latest message
  # size: largest message in bytes; an emulator.messages vector is 32 B + 8 B per value
  safe2rich: {writer: safe_vm, readers: [rich_vm], size: 256, semantics: cab}
  rich2safe: {writer: rich_vm, readers: [safe_vm], size: 256, semantics: cab}

bindings:
  usb0: {prefer: [socketcan, slcan-pty], channel: vcan0, bitrate: 500000}   # Scout CAN: 500 kbit/s (agilex_scout_can.md)
  eth0: {prefer: [udp-loopback, veth], port: 2368}                          # VLP-16 data port (velodyne_vlp16.md)
  uart0: {prefer: [pty], baud: 115200, framing: 8N1}
  usb1: {prefer: [shm-frame-ring], width: 640, height: 480, fps: 30, slots: 4}
  eth1: {prefer: [zenoh], zenoh: {mode: peer, listen: ["tcp/127.0.0.1:7447"], connect: [], multicast_scouting: false}}
