//! vitac-models: Burn modules of the fusion networks and their baselines.
//!
//! Empty until the training engine lands (issue: training and evaluation
//! engine, with STR-CMFNet end to end); the layout it will follow is in
//! DESIGN.md: shared blocks in `nn/`, one file per model in `models/`, and
//! `zoo.rs`, the one registry from a model name to its config and constructor.
