"""Contracts every room shares, importing nothing else of vlmrl.

errors (UserError), state (DrivingState, Termination, CollisionKind), world (the World protocol, its
snapshot, control, event and car-parameter types), graph (the LaneGraph schema), encoder (the Encoder
protocol), geometry (angles, frames, boxes) and vocabulary (traffic densities, the paper's goals).
"""
