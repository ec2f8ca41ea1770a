"""Serving the promoted model: which model that is (registry), the ONNX Runtime engine
(onnx_engine), the retrieval gallery (gallery), what an API process keeps loaded (model_server),
the answers both transports give (inference), and the grasp-map overlay (overlay)."""
