-- riftd_dk2.lua: a Wireshark dissector for the Oculus Rift DK2's HID reports (USB 2833:0021) in
-- usbmon captures (link type 220, what `riftd record` and dumpcap write).
--
-- Install:  cp riftd_dk2.lua ~/.local/lib/wireshark/plugins/      (Wireshark >= 3.6)
-- Or once:  tshark -X lua_script:riftd_dk2.lua -r capture.pcapng -Y dk2.sample_count
--
-- Decodes the tracker report (IN, id 11: every field; both sample slots in SI units, the 21-bit
-- MSB-first triplets unpacked; with NumSamples > 2 slot 0 is the firmware's average of the first
-- NumSamples - 1 samples), the DK1-format report (IN, id 1), and the feature reports of GET_REPORT /
-- SET_REPORT control transfers by report id. Layouts, names and units are riftd's docs/dk2-protocol.md
-- (the DK2 firmware and specification). Each sample is a subtree with its own number and time, as
-- `riftd dump` prints it: sample i of n <= 2 is SampleCount + i at SampleTimestamp - (n-1-i) ms; the
-- averaged slot carries the counter of its first sample and the midpoint time SampleTimestamp - n/2 ms.
--
-- Filter fields: dk2.report_id, dk2.sample_count, dk2.num_samples, dk2.timestamp_us, dk2.temperature,
-- dk2.sample.count, dk2.sample.time_us, dk2.sample.averaged, dk2.accel_x .. dk2.gyro_z, dk2.mag_x ..,
-- dk2.<report>.<field> for feature reports (dk2.range.accel_range_g, dk2.keepalivemux.interval_ms, ...).
-- Short, long or unknown reports carry expert info (dk2.expert.*).

local dk2 = Proto("dk2", "Oculus Rift DK2 HID report")
local F = {}
local fields = {}
local function field(key, pf)
    F[key] = pf
    fields[#fields + 1] = pf
end

field("report_id", ProtoField.uint8("dk2.report_id", "Report ID", base.DEC))
field("transfer", ProtoField.string("dk2.transfer", "Transfer"))
field("command_id", ProtoField.uint16("dk2.command_id", "CommandID", base.DEC))
field("num_samples", ProtoField.uint8("dk2.num_samples", "NumSamples", base.DEC))
field("sample_count", ProtoField.uint16("dk2.sample_count", "SampleCount (first sample)", base.DEC))
field("temperature", ProtoField.double("dk2.temperature", "Temperature (degC)"))
field("timestamp_us", ProtoField.uint32("dk2.timestamp_us", "SampleTimestamp (us, newest sample)", base.DEC))
field("timestamp_ms", ProtoField.uint16("dk2.timestamp_ms", "First sample's number (ms, DK1 format)", base.DEC))
field("sample", ProtoField.none("dk2.sample", "Sample"))
field("s_slot", ProtoField.uint8("dk2.sample.slot", "Slot", base.DEC))
field("s_count", ProtoField.uint16("dk2.sample.count", "Sample number (mod 65536)", base.DEC))
field("s_time", ProtoField.uint32("dk2.sample.time_us", "Sample time (us, mod 2^32)", base.DEC))
field("s_avg", ProtoField.bool("dk2.sample.averaged", "Averaged slot"))
field("s_avg_n", ProtoField.uint16("dk2.sample.averaged_of", "Samples averaged", base.DEC))
for _, a in ipairs({ "x", "y", "z" }) do
    field("accel_" .. a, ProtoField.double("dk2.accel_" .. a, "Accel " .. a .. " (m/s^2)"))
    field("accel_raw_" .. a, ProtoField.int32("dk2.accel_raw_" .. a, "Accel " .. a .. " raw (1e-4 m/s^2)"))
end
for _, a in ipairs({ "x", "y", "z" }) do
    field("gyro_" .. a, ProtoField.double("dk2.gyro_" .. a, "Gyro " .. a .. " (rad/s)"))
    field("gyro_raw_" .. a, ProtoField.int32("dk2.gyro_raw_" .. a, "Gyro " .. a .. " raw (1e-4 rad/s)"))
end
for _, a in ipairs({ "x", "y", "z" }) do
    field("mag_" .. a, ProtoField.double("dk2.mag_" .. a, "Mag " .. a .. " (gauss)"))
end
field("frame_count", ProtoField.uint16("dk2.frame_count", "FrameCount (vsyncs)", base.DEC))
field("frame_timestamp_us", ProtoField.uint32("dk2.frame_timestamp_us", "FrameTimestamp (us)", base.DEC))
field("frame_id", ProtoField.uint8("dk2.frame_id", "FrameID", base.DEC))
field("tracking_pattern", ProtoField.uint8("dk2.tracking_pattern", "TrackingPattern", base.DEC))
field("tracking_count", ProtoField.uint16("dk2.tracking_count", "TrackingCount", base.DEC))
field("tracking_timestamp_us", ProtoField.uint32("dk2.tracking_timestamp_us", "TrackingTimestamp (us)", base.DEC))

local ex_short = ProtoExpert.new("dk2.expert.short", "Report shorter than its layout",
    expert.group.MALFORMED, expert.severity.ERROR)
local ex_long = ProtoExpert.new("dk2.expert.long", "Report longer than its layout",
    expert.group.PROTOCOL, expert.severity.NOTE)
local ex_unknown = ProtoExpert.new("dk2.expert.unknown", "Report id not in the DK2's protocol",
    expert.group.UNDECODED, expert.severity.WARN)
local ex_nosamples = ProtoExpert.new("dk2.expert.no_samples", "NumSamples is 0: no sample in this report",
    expert.group.MALFORMED, expert.severity.WARN)
local ex_padbit = ProtoExpert.new("dk2.expert.pad_bit", "Unused lowest bit of a packed triplet is set",
    expert.group.MALFORMED, expert.severity.WARN)
dk2.experts = { ex_short, ex_long, ex_unknown, ex_nosamples, ex_padbit }

-- Feature reports (docs/dk2-protocol.md §3): {name, offset, kind[, arg]}; offsets include the id byte.
-- Kinds: u8 u16 u32 (little-endian integers), centi (s16 / 100), micro16 / micro32 (u16 / u32 * 1e-6),
-- triplet (packed 21-bit x y z * 1e-4), calmat (three packed rows, m_ii = 1 + v/S, m_ij = v/S with
-- S = 2^20 - 1), q (u16 / 2^arg), qb (u16 - 32768) / 2^19, text (arg bytes), bytes (arg bytes).
-- The same tables as riftd.drivers.dk2.reports (a test compares every field, both ways).
local FEATURES = {
    [2] = { "Config", 7, { { "flags", 3, "u8" }, { "packet_interval", 4, "u8" }, { "sample_rate", 5, "u16" } } },
    [3] = { "Calibrate", 69, { { "accel_offset", 3, "triplet" }, { "gyro_offset", 11, "triplet" },
        { "accel_matrix", 19, "calmat" }, { "gyro_matrix", 43, "calmat" }, { "temperature_c", 67, "centi" } } },
    [4] = { "Range", 8, { { "accel_range_g", 3, "u8" }, { "gyro_range_dps", 4, "u16" },
        { "mag_range_mgauss", 6, "u16" } } },
    [5] = { "Register", 6, {} },
    [6] = { "DFU", 4, {} },
    [7] = { "DK1KeepAlive", 5, {} },
    [8] = { "KeepAlive", 5, {} },
    [9] = { "DisplayInfo", 56, { { "distortion_type", 3, "u8" }, { "resolution_x", 4, "u16" },
        { "resolution_y", 6, "u16" }, { "screen_width_m", 8, "micro32" }, { "screen_height_m", 12, "micro32" },
        { "center_v_m", 16, "micro32" }, { "lens_separation_m", 20, "micro32" },
        { "lens_distance_l_m", 24, "micro32" }, { "lens_distance_r_m", 28, "micro32" },
        { "distortion_k_bits", 32, "u32x6" } } },
    [10] = { "Serial", 15, { { "serial", 3, "text", 12 } } },
    [12] = { "Tracking", 13, { { "pattern", 3, "u8" }, { "flags", 4, "u16" }, { "exposure_length_s", 6, "micro16" },
        { "frame_interval_s", 8, "micro16" }, { "vsync_offset_s", 10, "micro16" }, { "duty_cycle", 12, "u8" } } },
    [13] = { "Display", 16, { { "brightness", 3, "u8" }, { "flags", 4, "u32" }, { "persistence", 8, "u16" },
        { "lighting_offset", 10, "u16" }, { "pixel_settle_s", 12, "micro16" }, { "total_rows", 14, "u16" } } },
    [14] = { "MagCalibration", 52, {} },
    [15] = { "PositionCalibration", 30, {} },
    [16] = { "CustomPattern", 12, {} },
    [17] = { "KeepAliveMux", 6, { { "in_report", 3, "u8" }, { "interval_ms", 4, "u16" } } },
    [18] = { "Manufacturing", 16, {} },
    [19] = { "UUID", 23, { { "uuid", 3, "text", 20 } } },
    [20] = { "Temperature", 24, { { "version", 3, "u8" }, { "num_bins", 4, "u8" }, { "bin", 5, "u8" },
        { "num_samples", 6, "u8" }, { "sample", 7, "u8" }, { "target_temperature_c", 8, "centi" },
        { "actual_temperature_c", 10, "centi" }, { "time", 12, "u32" }, { "offset", 16, "triplet" } } },
    [21] = { "GyroOffset", 18, { { "version", 3, "u8" }, { "offset", 4, "triplet" }, { "timestamp_us", 12, "u32" },
        { "temperature_c", 16, "centi" } } },
    [22] = { "LensDistortion", 64, { { "num_distortions", 3, "u8" }, { "distortion_index", 4, "u8" },
        { "bitmask", 5, "u8" }, { "lens_type", 6, "u16" }, { "version", 8, "u16" }, { "eye_relief_m", 10, "micro16" },
        { "k", 12, "q14x11" }, { "max_r", 34, "q", 14 }, { "meters_per_tan_angle_at_center", 36, "q", 19 },
        { "chromatic_aberration", 38, "qbx4" }, { "reserved", 46, "bytes", 18 } } },
}

local INTEGER = { u8 = 1, u16 = 2, u32 = 4 }
local SIZE = { u8 = 1, u16 = 2, u32 = 4, centi = 2, micro16 = 2, micro32 = 4, triplet = 8, calmat = 24,
    q = 2, u32x6 = 24, q14x11 = 22, qbx4 = 8 }
local FF = {} -- "Report.field" -> ProtoField
for _, rep in pairs(FEATURES) do
    local prefix = "dk2." .. rep[1]:lower() .. "."
    for _, f in ipairs(rep[3]) do
        local abbr, kind = prefix .. f[1], f[3]
        local pf
        if INTEGER[kind] then
            pf = ProtoField.uint32(abbr, f[1], base.DEC)
        elseif kind == "u32x6" then
            pf = ProtoField.uint32(abbr, f[1], base.HEX)
        elseif kind == "text" then
            pf = ProtoField.string(abbr, f[1])
        elseif kind == "bytes" then
            pf = ProtoField.bytes(abbr, f[1])
        else
            pf = ProtoField.double(abbr, f[1])
        end
        FF[rep[1] .. "." .. f[1]] = pf
        fields[#fields + 1] = pf
    end
end
dk2.fields = fields

-- Three signed 21-bit integers from 8 bytes read as one big-endian u64 W (docs/dk2-protocol.md §2.2):
-- x = W >> 43, y = (W >> 22) & 0x1FFFFF, z = (W >> 1) & 0x1FFFFF, each sign-extended.
local function sext21(v)
    if v >= 0x100000 then return v - 0x200000 end
    return v
end
local function unpack21(range)
    local w = range:uint64()
    local x = w:rshift(43):band(0x1FFFFF):tonumber()
    local y = w:rshift(22):band(0x1FFFFF):tonumber()
    local z = w:rshift(1):band(0x1FFFFF):tonumber()
    return sext21(x), sext21(y), sext21(z), w:band(1):tonumber()
end

local function add_triplet(tree, range, names, raw_names)
    local x, y, z, pad = unpack21(range)
    local v = { x, y, z }
    for i = 1, 3 do
        tree:add(F[names[i]], range, v[i] * 1e-4)
        if raw_names then tree:add(F[raw_names[i]], range, v[i]) end
    end
    if pad ~= 0 then tree:add_proto_expert_info(ex_padbit) end
end

local ACCEL = { "accel_x", "accel_y", "accel_z" }
local ACCEL_RAW = { "accel_raw_x", "accel_raw_y", "accel_raw_z" }
local GYRO = { "gyro_x", "gyro_y", "gyro_z" }
local GYRO_RAW = { "gyro_raw_x", "gyro_raw_y", "gyro_raw_z" }

local function add_sample(tree, tvb, slot, slot_off, count, time_us, averaged_of)
    local st = tree:add(F.sample, tvb(slot_off, 16))
    st:set_text(string.format("Sample %d (slot %d)%s", count, slot,
        averaged_of > 0 and string.format(", average of %d", averaged_of) or ""))
    st:add(F.s_slot, slot)
    st:add(F.s_count, count % 65536)
    st:add(F.s_time, time_us % 4294967296)
    st:add(F.s_avg, averaged_of > 0)
    if averaged_of > 0 then st:add(F.s_avg_n, averaged_of) end
    add_triplet(st, tvb(slot_off, 8), ACCEL, ACCEL_RAW)
    add_triplet(st, tvb(slot_off + 8, 8), GYRO, GYRO_RAW)
end

local function add_mag(tree, tvb, off)
    local names = { "mag_x", "mag_y", "mag_z" }
    for i = 1, 3 do
        local r = tvb(off + 2 * (i - 1), 2)
        tree:add(F[names[i]], r, r:le_int() * 1e-4)
    end
end

-- IN 11 (§2.1, §2.3).
local function dissect_tracker(tvb, tree)
    tree:add_le(F.command_id, tvb(1, 2))
    local n = tvb(3, 1):uint()
    tree:add(F.num_samples, tvb(3, 1))
    local sc = tvb(4, 2):le_uint()
    tree:add_le(F.sample_count, tvb(4, 2))
    tree:add(F.temperature, tvb(6, 2), tvb(6, 2):le_int() / 100)
    local ts = tvb(8, 4):le_uint()
    tree:add_le(F.timestamp_us, tvb(8, 4))
    if n == 0 then
        tree:add_proto_expert_info(ex_nosamples)
    elseif n <= 2 then
        for i = 0, n - 1 do
            add_sample(tree, tvb, i, 12 + 16 * i, sc + i, ts - 1000 * (n - 1 - i), 0)
        end
    else
        add_sample(tree, tvb, 0, 12, sc, ts - 500 * n, n - 1)
        add_sample(tree, tvb, 1, 28, sc + n - 1, ts, 0)
    end
    add_mag(tree, tvb, 44)
    tree:add_le(F.frame_count, tvb(50, 2))
    tree:add_le(F.frame_timestamp_us, tvb(52, 4))
    tree:add(F.frame_id, tvb(56, 1))
    tree:add(F.tracking_pattern, tvb(57, 1))
    tree:add_le(F.tracking_count, tvb(58, 2))
    tree:add_le(F.tracking_timestamp_us, tvb(60, 4))
    return string.format("Tracker n=%d count=%d t=%d us", n, sc, ts)
end

-- IN 1 (§2.4): three slots and the 16-bit sample number (1 kHz, "timestamp_ms") of the first sample;
-- the newest is first + n - 1. With n > 3 slot 0 averages samples 0 .. n-3, whose mean lies (n+1)/2 ms
-- before the newest. Times are that ms counter in us, so they wrap every 65,536,000 us.
local function dissect_dk1(tvb, tree)
    local n = tvb(1, 1):uint()
    tree:add(F.num_samples, tvb(1, 1))
    local first = tvb(2, 2):le_uint()
    tree:add_le(F.timestamp_ms, tvb(2, 2))
    tree:add_le(F.command_id, tvb(4, 2))
    tree:add(F.temperature, tvb(6, 2), tvb(6, 2):le_int() / 100)
    local newest_us = (first + n - 1) % 65536 * 1000
    if n == 0 then
        tree:add_proto_expert_info(ex_nosamples)
    elseif n <= 3 then
        for i = 0, n - 1 do add_sample(tree, tvb, i, 8 + 16 * i, first + i, newest_us - 1000 * (n - 1 - i), 0) end
    else
        add_sample(tree, tvb, 0, 8, first, newest_us - 500 * (n + 1), n - 2)
        add_sample(tree, tvb, 1, 24, first + n - 2, newest_us - 1000, 0)
        add_sample(tree, tvb, 2, 40, first + n - 1, newest_us, 0)
    end
    add_mag(tree, tvb, 56)
    return string.format("DK1-format n=%d first=%d", n, first)
end

local CAL_S = 1048575 -- 2^20 - 1

local function dissect_feature(tvb, tree, id)
    local rep = FEATURES[id]
    tree:add_le(F.command_id, tvb(1, 2))
    for _, f in ipairs(rep[3]) do
        local name, off, kind, arg = f[1], f[2], f[3], f[4]
        local pf = FF[rep[1] .. "." .. name]
        if INTEGER[kind] then
            tree:add_le(pf, tvb(off, INTEGER[kind]))
        elseif kind == "centi" then
            tree:add(pf, tvb(off, 2), tvb(off, 2):le_int() / 100)
        elseif kind == "micro16" or kind == "micro32" then
            local r = tvb(off, SIZE[kind])
            tree:add(pf, r, r:le_uint() * 1e-6)
        elseif kind == "triplet" then
            local x, y, z = unpack21(tvb(off, 8))
            for _, v in ipairs({ x, y, z }) do tree:add(pf, tvb(off, 8), v * 1e-4) end
        elseif kind == "calmat" then
            for row = 0, 2 do
                local v = { unpack21(tvb(off + 8 * row, 8)) }
                for col = 0, 2 do
                    tree:add(pf, tvb(off + 8 * row, 8), (row == col and 1 or 0) + v[col + 1] / CAL_S)
                end
            end
        elseif kind == "q" then
            tree:add(pf, tvb(off, 2), tvb(off, 2):le_uint() / 2 ^ arg)
        elseif kind == "u32x6" then
            for k = 0, 5 do tree:add_le(pf, tvb(off + 4 * k, 4)) end
        elseif kind == "q14x11" then
            for k = 0, 10 do tree:add(pf, tvb(off + 2 * k, 2), tvb(off + 2 * k, 2):le_uint() / 2 ^ 14) end
        elseif kind == "qbx4" then
            for k = 0, 3 do
                tree:add(pf, tvb(off + 2 * k, 2), (tvb(off + 2 * k, 2):le_uint() - 32768) / 2 ^ 19)
            end
        elseif kind == "text" then
            tree:add(pf, tvb(off, arg), tvb(off, arg):raw())
        elseif kind == "bytes" then
            tree:add(pf, tvb(off, arg))
        end
    end
    return rep[1]
end

local IN_SIZES = { [1] = 62, [11] = 64 }

-- One report (data[0] is the id); `transfer` says where it came from.
local function dissect_report(tvb, pinfo, tree, transfer)
    local t = tree:add(dk2, tvb())
    t:add(F.transfer, transfer):set_generated()
    if tvb:len() < 1 then
        t:add_proto_expert_info(ex_short)
        return
    end
    local id = tvb(0, 1):uint()
    t:add(F.report_id, tvb(0, 1))
    local size, what
    if transfer == "IN" then
        size = IN_SIZES[id]
    elseif FEATURES[id] then
        size = FEATURES[id][2]
    end
    if size == nil then
        t:add_proto_expert_info(ex_unknown, string.format("Report id %d is not a DK2 %s report", id, transfer))
        return
    end
    if tvb:len() < size then
        t:add_proto_expert_info(ex_short, string.format("Report %d: %d bytes, its layout needs %d", id, tvb:len(), size))
        return
    end
    if tvb:len() > size then
        t:add_proto_expert_info(ex_long, string.format("Report %d: %d bytes, its layout has %d", id, tvb:len(), size))
    end
    if transfer == "IN" then
        what = id == 11 and dissect_tracker(tvb, t) or dissect_dk1(tvb, t)
    else
        what = dissect_feature(tvb, t, id)
    end
    t:append_text(": " .. what)
    pinfo.cols.protocol = "DK2"
    pinfo.cols.info:append(" DK2 " .. transfer .. " " .. what)
end

-- Control transfers: the setup stage's tvb starts at bRequest (packet-usb hands it on after
-- bmRequestType); GET_REPORT data arrives in the completion, which names its submit (usb.request_in).
local f_xfer = Field.new("usb.transfer_type")
local f_urb = Field.new("usb.urb_type")
local f_request_in = Field.new("usb.request_in")
local HID_GET_REPORT, HID_SET_REPORT = 0x01, 0x09
local setups = {} -- submit frame number -> bRequest

function dk2.dissector(tvb, pinfo, tree)
    local xfer = f_xfer()
    if xfer == nil then return 0 end
    if xfer.value == 1 then -- interrupt: IN reports
        dissect_report(tvb, pinfo, tree, "IN")
        return tvb:len()
    end
    if xfer.value ~= 2 then return 0 end
    local urb = f_urb()
    if urb ~= nil and (urb.value == 83 or urb.value == "S") then -- 83: ASCII S(ubmit)
        if tvb:len() < 7 then return 0 end
        local req = tvb(0, 1):uint()
        local report_type = tvb(2, 1):uint()
        if report_type ~= 3 then return 0 end -- feature reports only
        setups[pinfo.number] = req
        if req == HID_SET_REPORT and tvb:len() > 7 then
            dissect_report(tvb(7):tvb(), pinfo, tree, "SET_REPORT")
            return tvb:len()
        end
        return 0 -- the GET request itself: usbhid shows the setup fields
    end
    local ri = f_request_in()
    if ri ~= nil and setups[ri.value] == HID_GET_REPORT and tvb:len() > 0 then
        dissect_report(tvb, pinfo, tree, "GET_REPORT")
        return tvb:len()
    end
    return 0
end

-- packet-usb.c tries the "usb.product" table (idVendor << 16 | idProduct) with the device's descriptor
-- seen earlier in the capture; riftd's captures start with it.
DissectorTable.get("usb.product"):add(0x28330021, dk2)
