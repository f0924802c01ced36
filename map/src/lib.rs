//! lamp-map (to be written).
