//! lamp-model (to be written).
