"""The estimator's parameter table (PX4 EKF2 names where PX4 has the parameter).

Units differ from PX4's where the filter differs: PX4's EKF2 takes noise per prediction step at
its own rate; this filter takes densities, so a value does not depend on the IMU rate. Every
row says its unit. Names without a PX4 counterpart are marked "(ours)" in the description.
"""

from __future__ import annotations

from dataclasses import dataclass

from fc.params.table import ParamSpec, check_table_specs, validate_table


@dataclass(frozen=True)
class EstimatorParams:
    """Tuning of fc/estimation/ekf.py and fc/estimation/sensor_input.py (units per field)."""

    gyr_noise: float = 1.0e-4  # rad/s/rtHz
    gyr_b_noise: float = 2.0e-5  # rad/s/rt(s)
    gyr_scale: float = 0.01  # fraction
    acc_b_noise: float = 2.0e-4  # m/s^2/rt(s)
    gbias_init: float = 0.02  # rad/s, 1 sigma
    abias_init: float = 0.02  # m/s^2, 1 sigma
    acc_noise_sample: float = 0.02  # m/s^2 per sample
    grav_noise: float = 0.005  # g0
    grav_gate: float = 4.0  # SD
    acc_rej: float = 0.5  # m/s^2
    mag_decl_deg: float = 3.2  # deg
    mag_noise: float = 0.003  # gauss per sample
    head_noise: float = 0.005  # rad
    mag_gate: float = 3.0  # SD
    mag_chk_str: float = 0.2  # gauss
    mag_chk_inc_deg: float = 20.0  # deg
    gyr_b_lim: float = 0.15  # rad/s
    abl_lim: float = 0.4  # m/s^2
    predict_us: int = 40000  # us
    imu_loss_s: float = 0.1  # s (simulation time)
    frozen_samples: int = 50  # samples
    gyro_cutoff_hz: float = 40.0  # Hz
    gyro_nf0_hz: float = 0.0  # Hz
    gyro_nf0_bw_hz: float = 20.0  # Hz

    def __post_init__(self) -> None:
        validate_table(self, ESTIMATOR_PARAMS)


ESTIMATOR_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("EKF2_GYR_NOISE", "gyr_noise", 1.0e-4, 1e-6, 0.1, "rad/s/rtHz",
              "Gyro white-noise density for the attitude prediction (PX4: rad/s per step)"),
    ParamSpec("ATT_GYR_SCALE", "gyr_scale", 0.01, 0.0, 0.1, "",
              "(ours) Gyro scale-factor uncertainty (1 sigma, fraction): heading uncertainty "
              "grows by this times the angle turned about the vertical"),
    ParamSpec("EKF2_GYR_B_NOISE", "gyr_b_noise", 2.0e-5, 0.0, 0.01, "rad/s/rts",
              "Gyro bias random walk (process noise of the bias states)"),
    ParamSpec("EKF2_ACC_B_NOISE", "acc_b_noise", 2.0e-4, 0.0, 0.1, "m/s^2/rts",
              "Accelerometer bias random walk (process noise of the bias states)"),
    ParamSpec("EKF2_GBIAS_INIT", "gbias_init", 0.02, 0.0, 0.2, "rad/s",
              "1-sigma gyro switch-on bias (initial uncertainty)"),
    ParamSpec("EKF2_ABIAS_INIT", "abias_init", 0.02, 0.0, 0.5, "m/s^2",
              "1-sigma accelerometer switch-on bias (initial uncertainty)"),
    ParamSpec("EKF2_ACC_NOISE", "acc_noise_sample", 0.02, 1e-4, 1.0, "m/s^2",
              "Accelerometer noise of one IMU sample (standard deviation)"),
    ParamSpec("EKF2_GRAV_NOISE", "grav_noise", 0.005, 0.0, 10.0, "g0",
              "Floor of the gravity observation's noise (scale, misalignment, vibration)"),
    ParamSpec("EKF2_GRAV_GATE", "grav_gate", 4.0, 1.0, 100.0, "SD",
              "(ours) Gate of the gravity observation, standard deviations"),
    ParamSpec("ATT_ACC_REJ", "acc_rej", 0.5, 0.01, 10.0, "m/s^2",
              "(ours) Reject the accelerometer when its magnitude leaves g by more than this"),
    ParamSpec("EKF2_MAG_DECL", "mag_decl_deg", 3.2, -180.0, 180.0, "deg",
              "Magnetic declination (PX4 looks it up from the position; here the home's)"),
    ParamSpec("EKF2_MAG_NOISE", "mag_noise", 0.003, 1e-4, 1.0, "gauss",
              "Magnetometer noise of one sample (standard deviation)"),
    ParamSpec("EKF2_HEAD_NOISE", "head_noise", 0.005, 0.0, 1.0, "rad",
              "Floor of the magnetic heading observation's noise"),
    ParamSpec("EKF2_MAG_GATE", "mag_gate", 3.0, 1.0, 100.0, "SD",
              "Gate of the magnetic heading observation, standard deviations"),
    ParamSpec("EKF2_MAG_CHK_STR", "mag_chk_str", 0.2, 0.0, 1.0, "gauss",
              "Magnetic field strength check tolerance (disturbance rejection)"),
    ParamSpec("EKF2_MAG_CHK_INC", "mag_chk_inc_deg", 20.0, 0.0, 90.0, "deg",
              "Magnetic field inclination check tolerance (disturbance rejection)"),
    ParamSpec("EKF2_GYR_B_LIM", "gyr_b_lim", 0.15, 0.0, 0.4, "rad/s",
              "Gyro bias learning limit"),
    ParamSpec("EKF2_ABL_LIM", "abl_lim", 0.4, 0.0, 0.8, "m/s^2",
              "Accelerometer bias learning limit"),
    ParamSpec("EKF2_PREDICT_US", "predict_us", 40000, 1000, 100000, "us",
              "Fusion period: covariance prediction and observations", is_int=True),
    ParamSpec("COM_IMU_LOSS_T", "imu_loss_s", 0.1, 0.005, 5.0, "s",
              "(ours) IMU stream stale after this much simulation time: fail safe"),
    ParamSpec("SENS_IMU_FROZEN", "frozen_samples", 50, 5, 10000, "",
              "(ours) Identical consecutive IMU samples that declare the sensor frozen",
              is_int=True),
    ParamSpec("IMU_GYRO_CUTOFF", "gyro_cutoff_hz", 40.0, 0.0, 1000.0, "Hz",
              "Low pass of the control rates on the sensor path (0: off), PX4's default"),
    ParamSpec("IMU_GYRO_NF0_FRQ", "gyro_nf0_hz", 0.0, 0.0, 1000.0, "Hz",
              "Notch of the control rates (0: off)"),
    ParamSpec("IMU_GYRO_NF0_BW", "gyro_nf0_bw_hz", 20.0, 0.0, 100.0, "Hz",
              "Notch bandwidth"),
)

check_table_specs(EstimatorParams, ESTIMATOR_PARAMS)
