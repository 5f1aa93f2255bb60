#!/bin/sh
# Regenerate phonedeblur_pb2.py(i) from phonedeblur.proto (needs `pip install grpcio-tools`).
set -e
cd "$(dirname "$0")"
python -m grpc_tools.protoc -I. --python_out=. --pyi_out=. phonedeblur.proto
