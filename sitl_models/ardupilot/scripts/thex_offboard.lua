-- thex_offboard.lua: our controller's propeller setpoints from MAVLink to ArduPilot's motor outputs.
--
-- Contract (docs/ardupilot.md, "The command path"): SET_ACTUATOR_CONTROL_TARGET (139) to this
-- vehicle, group_mlx 0, controls[1..6] = motor output u of rotor 0..5 in [0, 1]
-- (u = (omega - omega_min)/(omega_max - omega_min)); PWM = MOT_PWM_MIN + u (MOT_PWM_MAX - MOT_PWM_MIN).
-- Written only while armed in the custom mode THEX_MODE (registered here). No command for
-- THEX_LOSS_MS of ArduPilot's clock while armed in it: mode THEX_FS_MODE and a STATUSTEXT;
-- the overrides lapse after THEX_OVERRIDE_MS and ArduPilot's own controllers fly.

local THEX_MODE = 30            -- ArduCopter reserves 30 for "offboard" (external/Lua control)
local THEX_LOSS_MS = 500        -- ms of ArduPilot's millis() without a command: failsafe
local THEX_OVERRIDE_MS = THEX_LOSS_MS + 100  -- each override's life (backstop if this script stops)
local THEX_FS_MODE = 17         -- BRAKE: stop and hold position and altitude, no pilot input
local PERIOD_MS = 1             -- run every ms: commands at up to 1 kHz
local TARGET_PERIOD_MS = 20     -- ArduPilot's own position target follows the vehicle at 50 Hz
local LIFT_ALT_M = 1.0          -- GUIDED take-off asked of ArduPilot when it believes it is landed
local N_MOTORS = 6
local MSG_ID = 139              -- SET_ACTUATOR_CONTROL_TARGET
-- payload after the 12-byte mavlink_message_t header: time_usec, controls[8], group, sys, comp
local PAYLOAD_FMT = "<I8ffffffffBBB"
local PAYLOAD_OFFSET = 13

local state = assert(vehicle:register_custom_mode(THEX_MODE, "THEX Offboard", "THEX"),
                     "thex_offboard: cannot register mode " .. THEX_MODE)
state:allow_entry(true)
mavlink:init(20, 1)
mavlink:register_rx_msgid(MSG_ID)

local sysid = math.floor(param:get("SYSID_THISMAV") or 1)
local pwm_min = math.floor(param:get("MOT_PWM_MIN") or 1000)
local pwm_max = math.floor(param:get("MOT_PWM_MAX") or 2000)

local taken = 0          -- commands written to the motors
local dropped = 0        -- commands not written (not armed in THEX_MODE, wrong group, older)
local newest_usec = -1   -- stamp of the newest command taken
local last_cmd_ms = nil  -- ArduPilot time of the last command taken
local engaged_ms = nil   -- ArduPilot time at which armed + THEX_MODE began
local failed = false     -- failsafe taken since engaging
local last_target_ms = 0
local last_report_ms = 0

local function pwm_of(u)
  if u ~= u or u < 0 then u = 0 elseif u > 1 then u = 1 end  -- NaN (u ~= u) → idle
  return math.floor(pwm_min + (pwm_max - pwm_min) * u + 0.5)
end

local lifted_ms = nil     -- ArduPilot time at which ArduPilot left its landed state in THEX_MODE
local takeoff_asked = false

local function follow_vehicle(now)
  -- Armed on the ground in THEX_MODE, ArduPilot believes it is landed whatever our commands do:
  -- underneath the overrides it keeps its motors at ground idle, it auto-disarms after
  -- DISARM_DELAY, and after a loss its BRAKE would idle the motors in the air. Its GUIDED
  -- take-off (the only way out of that state in a guided mode; its angle control panics on the
  -- 6DoF attitude controller) spools up and clears it; its outputs stay overridden by ours.
  if not vehicle:get_likely_flying() then
    lifted_ms = nil
    if not takeoff_asked then
      takeoff_asked = vehicle:start_takeoff(LIFT_ALT_M)
    end
    return
  end
  if lifted_ms == nil then
    lifted_ms = now
    gcs:send_text(6, string.format("thex: ArduPilot flying at %d ms", now))
  end
  -- keep ArduPilot's own position controller at the vehicle (so it takes over from there)
  local pos = ahrs:get_relative_position_NED_origin()
  local vel = ahrs:get_velocity_NED()
  if pos and vel then
    vehicle:set_target_posvelaccel_NED(pos, vel, Vector3f(), true, math.deg(ahrs:get_yaw_rad()),
                                       false, 0, false)
  end
end

local function update()
  local now = millis():toint()
  local active = arming:is_armed() and vehicle:get_mode() == THEX_MODE
  if active and engaged_ms == nil then
    engaged_ms, failed, newest_usec = now, false, -1
    gcs:send_text(6, string.format("thex: offboard engaged at %d ms", now))
  elseif not active then
    engaged_ms, takeoff_asked = nil, false
  end

  local newest = nil
  while true do
    local msg = mavlink:receive_chan()
    if not msg then break end
    local t_usec, c1, c2, c3, c4, c5, c6, _, _, group, tsys = string.unpack(PAYLOAD_FMT, msg, PAYLOAD_OFFSET)
    if group == 0 and (tsys == sysid or tsys == 0) and t_usec >= newest_usec then
      if newest then dropped = dropped + 1 end
      newest_usec = t_usec
      newest = {c1, c2, c3, c4, c5, c6}
    else
      dropped = dropped + 1
    end
  end

  if newest then
    if active then
      for i = 1, N_MOTORS do
        SRV_Channels:set_output_pwm_chan_timeout(i - 1, pwm_of(newest[i]), THEX_OVERRIDE_MS)
      end
      taken = taken + 1
      last_cmd_ms = now
    else
      dropped = dropped + 1
    end
  end

  if active then
    local since = now - math.max(engaged_ms, last_cmd_ms or engaged_ms)
    if since > THEX_LOSS_MS and not failed then
      failed = true
      local mode = THEX_FS_MODE
      if not vehicle:set_mode(mode) then
        mode = 9  -- LAND, if BRAKE is refused (no position estimate)
        vehicle:set_mode(mode)
      end
      gcs:send_text(4, string.format("thex: commands lost %d ms at %d ms, mode %d", since, now, mode))
    end
    if now - last_target_ms >= TARGET_PERIOD_MS then
      last_target_ms = now
      follow_vehicle(now)
    end
    if now - last_report_ms >= 1000 then
      last_report_ms = now
      gcs:send_named_float("THX_CMDS", taken)
      gcs:send_named_float("THX_DROP", dropped)
    end
  end
  return update, PERIOD_MS
end

gcs:send_text(6, string.format("thex: offboard script ready, mode %d, loss %d ms", THEX_MODE, THEX_LOSS_MS))
return update()
