//! Exports of a store for Drishti, VTK/ParaView, NRRD readers, Fiji and raw.
