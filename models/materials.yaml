# Soil material table (DESIGN.md). Scenario files may override any field per material.
# density: bank density, kg/m^3; swell: loose volume / bank volume; cohesion: Pa (bank state; loose has none);
# friction_deg / wall_friction_deg: internal and soil-steel friction; repose_deg: angle of repose of loose
# material; reflectivity: VLP-16 diffuse scale 0-100 (paper, Table 3); color: mean RGB 0-1 of its texture;
# texture_contrast: relative RMS of its colour texture (low contrast -> stereo dropouts); force_index_n: the
# bucket cylinder's net force at a dig's contact point in it (paper Table 3, N): what the 5D map's fused
# classifier expects (perception.map5d), never read by the simulator, whose forces come out of the physics.
# Cohesion recalibrated (experiments/FORCE_CALIBRATION.md), with scenario5d's dig depths, so that its force indices
# at the contact point lie at Table 3's values: dumped materials 4.4-5.5 kPa (damp, placed), natural ground
# 9.5-15.3 kPa (soft to firm); density, friction and reflectivity as before (recalibrated for the cut at the
# cells' centres, FORCE_CALIBRATION.md §11, again for the soil's wrench in the physics substeps, §12, and for the
# index's 0.15 s window, §13).
sand:              {density: 1700.0, swell: 1.12, cohesion: 5300.0, friction_deg: 33.0, wall_friction_deg: 22.0, repose_deg: 34.0, reflectivity: 70.0, color: [0.86, 0.76, 0.55], texture_contrast: 0.06, force_index_n: 2050.0}
sand_soil_mixture: {density: 1800.0, swell: 1.20, cohesion: 5505.0, friction_deg: 32.0, wall_friction_deg: 20.0, repose_deg: 36.0, reflectivity: 27.0, color: [0.62, 0.50, 0.36], texture_contrast: 0.14, force_index_n: 2000.0}
soil:              {density: 1700.0, swell: 1.25, cohesion: 4355.0, friction_deg: 30.0, wall_friction_deg: 19.0, repose_deg: 37.0, reflectivity: 14.0, color: [0.40, 0.30, 0.20], texture_contrast: 0.18, force_index_n: 1900.0}
natural_ground_1:  {density: 1850.0, swell: 1.30, cohesion: 15280.0, friction_deg: 32.0, wall_friction_deg: 20.0, repose_deg: 38.0, reflectivity: 35.0, color: [0.55, 0.47, 0.36], texture_contrast: 0.22, force_index_n: 1900.0}
natural_ground_2:  {density: 1900.0, swell: 1.30, cohesion: 9480.0, friction_deg: 31.0, wall_friction_deg: 20.0, repose_deg: 38.0, reflectivity: 27.0, color: [0.47, 0.40, 0.30], texture_contrast: 0.22, force_index_n: 2250.0}
natural_ground_3:  {density: 1950.0, swell: 1.35, cohesion: 13860.0, friction_deg: 30.0, wall_friction_deg: 19.0, repose_deg: 39.0, reflectivity: 21.0, color: [0.38, 0.32, 0.25], texture_contrast: 0.24, force_index_n: 2200.0}
