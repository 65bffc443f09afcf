"""The offline VLM's own data and training: scenes from the simulator, captions from ground truth, LiT
training and the separation measure (ROC AUC of language goals on danger vs safe frames).

It sits above the simulator and the renderer it draws scenes with; the trained model is loaded as an
encoder by `vlmrl.vlm.sandbox`, which knows nothing of how it was made.
"""
