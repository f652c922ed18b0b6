<!-- 10-DOF, 7 kg, ~0.35 m biped of the MoE fall-recovery paper (Section V-A-2).
     Collision geometry is primitives only (group 3, hidden); visual geometry is group 2.
     Position actuators are the PD law of eq. 6 (desired velocity 0), evaluated inside every 200 Hz
     physics step; forcerange is the 14 Nm peak-torque clip. The robot description next to this file
     (biped10.toml) carries everything the learning code needs to know about the robot. -->
<mujoco model="biped10">
  <compiler angle="radian" autolimits="true"/>
  <!-- iterations 20, not 8: with 8, low friction (0.1-0.2, below tan 15 deg) on 15 deg slopes left the contact
       solver unconverged and 17 of 400 flailing robots exploded within 3 s; 20 gave 0 at the same speed (the
       solver stops early once converged). README, "Unstable robots". -->
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" iterations="20" ls_iterations="6">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="2M"/>

  <default>
    <joint armature="0.01" damping="0.1" frictionloss="0.03"/>
    <position kp="20" kv="0.5" forcerange="-14 14" inheritrange="1"/>
    <geom contype="0" conaffinity="1" condim="3" friction="0.8 0.02 0.01" solref="0.01 1"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" density="0" rgba="0.82 0.84 0.88 1"/>
      <default class="motor"><geom type="cylinder" size="0.028 0.022" rgba="0.2 0.22 0.26 1"/></default>
      <default class="accent"><geom rgba="0.95 0.45 0.1 1"/></default>
    </default>
    <default class="collision"><geom group="3" rgba="0.4 0.6 0.9 0.4"/></default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.38" rgb2="0.26 0.28 0.31" width="512" height="512"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0 -1" directional="true" castshadow="true"/>
    <!-- Tilted per robot for slopes (geom_quat); contype 1 so it collides with the robot (conaffinity 1). -->
    <geom name="floor" type="plane" size="0 0 0.05" material="floor" contype="1" conaffinity="1"/>

    <body name="base" pos="0 0 0.35">
      <freejoint name="root"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <site name="head" pos="0 0 0.16" size="0.012"/>
      <inertial pos="0 0 0.04" mass="4.0" diaginertia="0.040 0.034 0.018"/>
      <geom name="torso" class="collision" type="box" size="0.07 0.10 0.10" pos="0 0 0.05"/>
      <geom class="visual" type="box" size="0.068 0.098 0.098" pos="0 0 0.05"/>
      <geom class="accent" type="box" size="0.071 0.06 0.02" pos="0 0 0.12"/>
      <geom class="visual" type="sphere" size="0.035" pos="0 0 0.16" rgba="0.2 0.22 0.26 1"/>
      <site name="torso_touch" type="box" size="0.075 0.105 0.105" pos="0 0 0.05" rgba="0 0 0 0"/>

      <!-- Left leg (+y). Joint axes: yaw z, roll x (+ = abduction), pitch y (+ = leg back). -->
      <body name="left_hip_yaw_link" pos="0 0.06 -0.06">
        <joint name="left_hip_yaw" axis="0 0 1" range="-0.8 0.8"/>
        <inertial pos="0 0 -0.01" mass="0.3" diaginertia="3e-4 3e-4 2e-4"/>
        <geom class="motor" pos="0 0 -0.005"/>
        <body name="left_hip_roll_link" pos="0 0 -0.03">
          <joint name="left_hip_roll" axis="1 0 0" range="-0.5 0.6"/>
          <inertial pos="0 0 -0.01" mass="0.3" diaginertia="3e-4 3e-4 2e-4"/>
          <geom class="motor" euler="0 1.5708 0"/>
          <body name="left_thigh" pos="0 0 -0.02">
            <joint name="left_hip_pitch" axis="0 1 0" range="-2.2 1.0"/>
            <inertial pos="0 0 -0.04" mass="0.4" diaginertia="5e-4 5e-4 1.5e-4"/>
            <geom name="left_thigh" class="collision" type="capsule" fromto="0 0 0 0 0 -0.1" size="0.025"/>
            <geom class="visual" type="capsule" fromto="0 0 -0.01 0 0 -0.09" size="0.024"/>
            <geom class="motor" euler="1.5708 0 0"/>
            <body name="left_calf" pos="0 0 -0.1">
              <joint name="left_knee" axis="0 1 0" range="-0.06 2.4"/>
              <inertial pos="0 0 -0.04" mass="0.3" diaginertia="4e-4 4e-4 1e-4"/>
              <geom name="left_calf" class="collision" type="capsule" fromto="0 0 0 0 0 -0.1" size="0.02"/>
              <geom class="visual" type="capsule" fromto="0 0 -0.01 0 0 -0.09" size="0.019"/>
              <geom class="motor" euler="1.5708 0 0" size="0.024 0.02"/>
              <body name="left_foot" pos="0 0 -0.1">
                <joint name="left_ankle_pitch" axis="0 1 0" range="-1.0 1.0"/>
                <inertial pos="0.01 0 -0.02" mass="0.2" diaginertia="1e-4 2e-4 2e-4"/>
                <geom name="left_foot" class="collision" type="box" size="0.06 0.03 0.01" pos="0.01 0 -0.03"/>
                <geom class="accent" type="box" size="0.06 0.03 0.01" pos="0.01 0 -0.03"/>
                <site name="left_foot" pos="0.01 0 -0.04" size="0.01"/>
                <site name="left_foot_touch" type="box" size="0.065 0.035 0.015" pos="0.01 0 -0.03" rgba="0 0 0 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- Right leg (-y), mirror of the left. -->
      <body name="right_hip_yaw_link" pos="0 -0.06 -0.06">
        <joint name="right_hip_yaw" axis="0 0 1" range="-0.8 0.8"/>
        <inertial pos="0 0 -0.01" mass="0.3" diaginertia="3e-4 3e-4 2e-4"/>
        <geom class="motor" pos="0 0 -0.005"/>
        <body name="right_hip_roll_link" pos="0 0 -0.03">
          <joint name="right_hip_roll" axis="1 0 0" range="-0.6 0.5"/>
          <inertial pos="0 0 -0.01" mass="0.3" diaginertia="3e-4 3e-4 2e-4"/>
          <geom class="motor" euler="0 1.5708 0"/>
          <body name="right_thigh" pos="0 0 -0.02">
            <joint name="right_hip_pitch" axis="0 1 0" range="-2.2 1.0"/>
            <inertial pos="0 0 -0.04" mass="0.4" diaginertia="5e-4 5e-4 1.5e-4"/>
            <geom name="right_thigh" class="collision" type="capsule" fromto="0 0 0 0 0 -0.1" size="0.025"/>
            <geom class="visual" type="capsule" fromto="0 0 -0.01 0 0 -0.09" size="0.024"/>
            <geom class="motor" euler="1.5708 0 0"/>
            <body name="right_calf" pos="0 0 -0.1">
              <joint name="right_knee" axis="0 1 0" range="-0.06 2.4"/>
              <inertial pos="0 0 -0.04" mass="0.3" diaginertia="4e-4 4e-4 1e-4"/>
              <geom name="right_calf" class="collision" type="capsule" fromto="0 0 0 0 0 -0.1" size="0.02"/>
              <geom class="visual" type="capsule" fromto="0 0 -0.01 0 0 -0.09" size="0.019"/>
              <geom class="motor" euler="1.5708 0 0" size="0.024 0.02"/>
              <body name="right_foot" pos="0 0 -0.1">
                <joint name="right_ankle_pitch" axis="0 1 0" range="-1.0 1.0"/>
                <inertial pos="0.01 0 -0.02" mass="0.2" diaginertia="1e-4 2e-4 2e-4"/>
                <geom name="right_foot" class="collision" type="box" size="0.06 0.03 0.01" pos="0.01 0 -0.03"/>
                <geom class="accent" type="box" size="0.06 0.03 0.01" pos="0.01 0 -0.03"/>
                <site name="right_foot" pos="0.01 0 -0.04" size="0.01"/>
                <site name="right_foot_touch" type="box" size="0.065 0.035 0.015" pos="0.01 0 -0.03" rgba="0 0 0 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="left_hip_yaw" joint="left_hip_yaw"/>
    <position name="left_hip_roll" joint="left_hip_roll"/>
    <position name="left_hip_pitch" joint="left_hip_pitch"/>
    <position name="left_knee" joint="left_knee" kp="25" kv="0.6"/>
    <position name="left_ankle_pitch" joint="left_ankle_pitch" kp="15" kv="0.4"/>
    <position name="right_hip_yaw" joint="right_hip_yaw"/>
    <position name="right_hip_roll" joint="right_hip_roll"/>
    <position name="right_hip_pitch" joint="right_hip_pitch"/>
    <position name="right_knee" joint="right_knee" kp="25" kv="0.6"/>
    <position name="right_ankle_pitch" joint="right_ankle_pitch" kp="15" kv="0.4"/>
  </actuator>

  <!-- Everything observations and rewards need comes back in rollout's sensordata; the order here is
       the layout that training/sim/snapshot.py (SensorLayout) reads by name. -->
  <sensor>
    <jointpos name="q_left_hip_yaw" joint="left_hip_yaw"/>
    <jointpos name="q_left_hip_roll" joint="left_hip_roll"/>
    <jointpos name="q_left_hip_pitch" joint="left_hip_pitch"/>
    <jointpos name="q_left_knee" joint="left_knee"/>
    <jointpos name="q_left_ankle_pitch" joint="left_ankle_pitch"/>
    <jointpos name="q_right_hip_yaw" joint="right_hip_yaw"/>
    <jointpos name="q_right_hip_roll" joint="right_hip_roll"/>
    <jointpos name="q_right_hip_pitch" joint="right_hip_pitch"/>
    <jointpos name="q_right_knee" joint="right_knee"/>
    <jointpos name="q_right_ankle_pitch" joint="right_ankle_pitch"/>
    <jointvel name="dq_left_hip_yaw" joint="left_hip_yaw"/>
    <jointvel name="dq_left_hip_roll" joint="left_hip_roll"/>
    <jointvel name="dq_left_hip_pitch" joint="left_hip_pitch"/>
    <jointvel name="dq_left_knee" joint="left_knee"/>
    <jointvel name="dq_left_ankle_pitch" joint="left_ankle_pitch"/>
    <jointvel name="dq_right_hip_yaw" joint="right_hip_yaw"/>
    <jointvel name="dq_right_hip_roll" joint="right_hip_roll"/>
    <jointvel name="dq_right_hip_pitch" joint="right_hip_pitch"/>
    <jointvel name="dq_right_knee" joint="right_knee"/>
    <jointvel name="dq_right_ankle_pitch" joint="right_ankle_pitch"/>
    <gyro name="imu_gyro" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <framepos name="base_pos" objtype="site" objname="imu"/>
    <framelinvel name="base_linvel" objtype="site" objname="imu"/>
    <framepos name="head_pos" objtype="site" objname="head"/>
    <framepos name="left_foot_pos" objtype="site" objname="left_foot"/>
    <framepos name="right_foot_pos" objtype="site" objname="right_foot"/>
    <framezaxis name="left_foot_zaxis" objtype="site" objname="left_foot"/>
    <framezaxis name="right_foot_zaxis" objtype="site" objname="right_foot"/>
    <touch name="left_foot_touch" site="left_foot_touch"/>
    <touch name="right_foot_touch" site="right_foot_touch"/>
    <touch name="torso_touch" site="torso_touch"/>
    <actuatorfrc name="tau_left_hip_yaw" actuator="left_hip_yaw"/>
    <actuatorfrc name="tau_left_hip_roll" actuator="left_hip_roll"/>
    <actuatorfrc name="tau_left_hip_pitch" actuator="left_hip_pitch"/>
    <actuatorfrc name="tau_left_knee" actuator="left_knee"/>
    <actuatorfrc name="tau_left_ankle_pitch" actuator="left_ankle_pitch"/>
    <actuatorfrc name="tau_right_hip_yaw" actuator="right_hip_yaw"/>
    <actuatorfrc name="tau_right_hip_roll" actuator="right_hip_roll"/>
    <actuatorfrc name="tau_right_hip_pitch" actuator="right_hip_pitch"/>
    <actuatorfrc name="tau_right_knee" actuator="right_knee"/>
    <actuatorfrc name="tau_right_ankle_pitch" actuator="right_ankle_pitch"/>
  </sensor>

  <keyframe>
    <!-- qpos: base xyz, base quat wxyz, then the 10 joints in actuator order. -->
    <key name="stand" qpos="0 0 0.337 1 0 0 0  0 0 -0.3 0.7 -0.4  0 0 -0.3 0.7 -0.4"
         ctrl="0 0 -0.3 0.7 -0.4  0 0 -0.3 0.7 -0.4"/>
    <key name="supine" qpos="0 0 0.09 0.7071 0 -0.7071 0  0 0 0 0 0  0 0 0 0 0"/>
    <key name="prone" qpos="0 0 0.09 0.7071 0 0.7071 0  0 0 0 0 0  0 0 0 0 0"/>
    <key name="left" qpos="0 0 0.11 0.7071 -0.7071 0 0  0 0 0 0 0  0 0 0 0 0"/>
    <key name="right" qpos="0 0 0.11 0.7071 0.7071 0 0  0 0 0 0 0  0 0 0 0 0"/>
  </keyframe>
</mujoco>
