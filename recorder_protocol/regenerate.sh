#!/bin/sh
# Regenerate phonedeblur_pb2.py(i) from phonedeblur.proto.
#
# Use grpcio-tools 1.69-1.71 (protoc 29): its code asks only for protobuf >= 5.29.0 at run
# time, and protobuf's runtimes accept older generated code, so the same files run on
# protobuf 5.29 ... 7.x (tests/test_packaging.py checks the floor in pyproject.toml). A
# newer protoc would force every user onto its runtime. In a scratch virtualenv:
#   pip install 'grpcio-tools>=1.69,<1.72'
set -e
cd "$(dirname "$0")"
python -m grpc_tools.protoc -I. --python_out=. --pyi_out=. phonedeblur.proto
