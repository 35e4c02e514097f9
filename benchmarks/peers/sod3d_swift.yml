# SWIFT parameters for the jaxsph / issue-21 3-D Sod tube (periodic 2 x 0.5 x 0.5, N = 104 976, t_end 0.2).
# Based on SWIFT's examples/HydroTests/SodShock_3D/sodShock.yml.  The run script copies this file and sets
# file_name.
InternalUnitSystem:
  UnitMass_in_cgs:     1
  UnitLength_in_cgs:   1
  UnitVelocity_in_cgs: 1
  UnitCurrent_in_cgs:  1
  UnitTemp_in_cgs:     1

TimeIntegration:
  time_begin: 0.
  time_end:   0.2
  dt_min:     1e-7
  dt_max:     1e-2     # as SWIFT's own Sod example; GADGET-2 gets MaxSizeTimestep 0.01 too

Snapshots:
  basename:   sod3d    # writes sod3d_0000.hdf5 (t = 0) and sod3d_0001.hdf5 (t = 0.2)
  time_first: 0.
  delta_time: 0.2

Statistics:
  delta_time: 0.2

SPH:
  resolution_eta:  1.2348   # 48 neighbours with the cubic spline (4/3 pi (1.825742 eta)^3 = 48)
  CFL_condition:   0.1      # dt = 2 C kernel_gamma h / v_sig = 2 C H / v_sig (H: support radius), as GADGET-2
  viscosity_alpha: 0.8      # gadget2 SPH: Monaghan AV with the Balsara switch (the default is 0.8 anyway)
  minimal_temperature: 0

InitialConditions:
  file_name:  ./ics_swift.hdf5
  periodic:   1
