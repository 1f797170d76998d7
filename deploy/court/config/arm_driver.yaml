# Example settings for the court; every field is documented in services/arm_driver/README.md.
bus:
  connect: [tcp/127.0.0.1:7447]
backend:
  type: wam_bridge
  host: 192.168.1.20
  port: 5007
