"""Generated gRPC code for the curiosity wire protocol (sources in proto/)."""
