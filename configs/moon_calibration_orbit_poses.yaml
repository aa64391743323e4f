# The calibration orbit of the moon-world detector (configs/moon_calibration_orbit.yaml): the CRESENT-365
# orbit design (configs/cresent365.yaml) started 30 days later, for 3 days: the same forward pointing and a
# similar Sun in the image as the evaluated first days of CRESENT-365, over other images of the Moon (a polar
# track crosses theirs near the poles; the overlap was not measured).
orbit:
  a_km: 1837.7            # semi-major axis
  e: 3.8e-4               # eccentricity
  i_deg: 90.0             # inclination
  raan_deg: 227.0         # longitude of the ascending node
  argp_deg: 295.0         # argument of periapsis
  nu_deg: 91.0            # true anomaly at the start epoch
  elements_frame: ORBIT_INERTIAL   # Moon-fixed axes frozen at start_utc (docs/conventions.md); or J2000
schedule:
  start_utc: "2025-03-22T00:00:00"
  step_s: 1200.0
  duration_days: 3.0       # 216 epochs
camera:
  width_px: 1024
  height_px: 1024
  fov_deg: 60.0           # horizontal; f = 886.81 px, the authors' public calibration
  off_nadir_deg: 40.0     # towards the along-track direction (forward-looking)
illumination:
  max_solar_angle_deg: 90.0   # keep phi = angle(boresight ground point, Sun) <= this
spice:
  meta_kernel: null       # null: embedded default (DE421 SPK built from the de421 package, IAU_MOON)
  moon_frame: IAU_MOON    # MOON_ME with the LRO kernels (needs meta_kernel)
output:
  csv: true
  flight_file: true       # PANGU poses.fli: start x y z yaw pitch roll
