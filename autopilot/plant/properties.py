"""Every JSBSim property the harness reads or writes, named once (issue 13).

The name of a constant is its property path in capitals, "/" and "-" as "_"; the aircraft's
command properties (elevator, throttle, aileron, rudder, pitch trim) are the profile's
`[commands]` (autopilot.profile), not here. Units are in the paths (JSBSim's convention).
"""

from __future__ import annotations

# accelerations/
ACCELERATIONS_NZ = "accelerations/Nz"
ACCELERATIONS_PDOT_RAD_SEC2 = "accelerations/pdot-rad_sec2"
ACCELERATIONS_QDOT_RAD_SEC2 = "accelerations/qdot-rad_sec2"
ACCELERATIONS_RDOT_RAD_SEC2 = "accelerations/rdot-rad_sec2"
ACCELERATIONS_UDOT_FT_SEC2 = "accelerations/udot-ft_sec2"
ACCELERATIONS_VDOT_FT_SEC2 = "accelerations/vdot-ft_sec2"
ACCELERATIONS_WDOT_FT_SEC2 = "accelerations/wdot-ft_sec2"

# aero/
AERO_ALPHA_RAD = "aero/alpha-rad"
AERO_ALPHADOT_RAD_SEC = "aero/alphadot-rad_sec"
AERO_BETA_RAD = "aero/beta-rad"

# ap/
AP_ALTITUDE_HOLD = "ap/altitude_hold"
AP_ALTITUDE_SETPOINT = "ap/altitude_setpoint"
AP_ELEVATOR_CMD = "ap/elevator_cmd"

# atmosphere/
ATMOSPHERE_DENSITY_ALTITUDE = "atmosphere/density-altitude"
ATMOSPHERE_RANDOMSEED = "atmosphere/randomseed"
ATMOSPHERE_TURB_TYPE = "atmosphere/turb-type"
ATMOSPHERE_TURBULENCE_MILSPEC_SEVERITY = "atmosphere/turbulence/milspec/severity"
ATMOSPHERE_TURBULENCE_MILSPEC_WINDSPEED_AT_20FT_AGL_FPS = "atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"
ATMOSPHERE_WIND_DOWN_FPS = "atmosphere/wind-down-fps"

# attitude/
ATTITUDE_PHI_RAD = "attitude/phi-rad"
ATTITUDE_PSI_RAD = "attitude/psi-rad"
ATTITUDE_THETA_RAD = "attitude/theta-rad"

# fcs/
FCS_MIXTURE_CMD_NORM = "fcs/mixture-cmd-norm"
FCS_MIXTURE_POS_NORM = "fcs/mixture-pos-norm"

# gear/
GEAR_WOW = "gear/wow"

# ic/
IC_BETA_DEG = "ic/beta-deg"
IC_GAMMA_DEG = "ic/gamma-deg"
IC_H_SL_FT = "ic/h-sl-ft"
IC_P_RAD_SEC = "ic/p-rad_sec"
IC_PHI_DEG = "ic/phi-deg"
IC_PHI_RAD = "ic/phi-rad"
IC_PSI_TRUE_RAD = "ic/psi-true-rad"
IC_Q_RAD_SEC = "ic/q-rad_sec"
IC_R_RAD_SEC = "ic/r-rad_sec"
IC_THETA_RAD = "ic/theta-rad"
IC_U_FPS = "ic/u-fps"
IC_V_FPS = "ic/v-fps"
IC_VC_KTS = "ic/vc-kts"
IC_VT_FPS = "ic/vt-fps"
IC_W_FPS = "ic/w-fps"

# inertia/
INERTIA_IYY_SLUGS_FT2 = "inertia/iyy-slugs_ft2"
INERTIA_MASS_SLUGS = "inertia/mass-slugs"
INERTIA_POINTMASS_LOCATION_X_INCHES = "inertia/pointmass-location-X-inches"
INERTIA_POINTMASS_WEIGHT_LBS = "inertia/pointmass-weight-lbs"
INERTIA_WEIGHT_LBS = "inertia/weight-lbs"

# position/
POSITION_H_AGL_FT = "position/h-agl-ft"
POSITION_H_SL_FT = "position/h-sl-ft"

# propulsion/
PROPULSION_ENGINE_ENGINE_RPM = "propulsion/engine/engine-rpm"
PROPULSION_ENGINE_POWER_HP = "propulsion/engine/power-hp"
PROPULSION_SET_RUNNING = "propulsion/set-running"

# simulation/
SIMULATION_RANDOMSEED = "simulation/randomseed"

# velocities/
VELOCITIES_H_DOT_FPS = "velocities/h-dot-fps"
VELOCITIES_P_RAD_SEC = "velocities/p-rad_sec"
VELOCITIES_PHIDOT_RAD_SEC = "velocities/phidot-rad_sec"
VELOCITIES_PSIDOT_RAD_SEC = "velocities/psidot-rad_sec"
VELOCITIES_Q_RAD_SEC = "velocities/q-rad_sec"
VELOCITIES_R_RAD_SEC = "velocities/r-rad_sec"
VELOCITIES_THETADOT_RAD_SEC = "velocities/thetadot-rad_sec"
VELOCITIES_U_FPS = "velocities/u-fps"
VELOCITIES_V_FPS = "velocities/v-fps"
VELOCITIES_VC_KTS = "velocities/vc-kts"
VELOCITIES_VT_FPS = "velocities/vt-fps"
VELOCITIES_W_FPS = "velocities/w-fps"
