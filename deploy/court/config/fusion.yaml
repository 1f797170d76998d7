# Example settings for the court (edit for yours); every field is documented in services/fusion/README.md.
bus:
  connect: [tcp/127.0.0.1:7447]
