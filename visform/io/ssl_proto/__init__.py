"""visform's description of SSL-Vision's messages (ssl_vision.proto) and the
module protoc generated from it (ssl_vision_pb2.py, checked in; the command
that made it heads the .proto). Read through visform.io.ssl_vision."""
