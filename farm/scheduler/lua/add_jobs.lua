-- Plan jobs. ARGV[3]: initial state ('planned' or 'queued'); then three arguments per
-- job: its id, its hash fields as a flat JSON object of strings ('run' and 'group'
-- among them) and its spec (the hash's 'spec' field, kept out of the JSON so it is not
-- escaped twice). Existing jobs are left alone, so planning is idempotent. Returns the
-- ids that were created.
--
-- What common.lua's add_job and move do for one job, for a whole batch: the job's
-- hash in one HSET (its state and its share of the counters included), its index
-- sets and its event; the run's counters once per batch, summed.
local state = ARGV[3]
local added = {}
local sums = {} -- hash key -> field -> amount
local function bump(key, field, by)
  local h = sums[key]
  if not h then h = {}; sums[key] = h end
  h[field] = (h[field] or 0) + by
end
local started = {} -- run -> its jobs index has been looked at
local members = {} -- index set -> {score, id, score, id, ...}, one ZADD per batch
local function push(key, score, id)
  local m = members[key]
  if not m then m = {}; members[key] = m end
  m[#m + 1] = score
  m[#m + 1] = id
end
for i = 4, #ARGV, 3 do
  local id = ARGV[i]
  local k = jkey(id)
  if redis.call('EXISTS', k) == 0 then
    local f = cjson.decode(ARGV[i + 1])
    local args = {k, 'spec', ARGV[i + 2]}
    for name, value in pairs(f) do
      args[#args + 1] = name
      args[#args + 1] = value
    end
    local run, group = f['run'], f['group']
    if not started[run] then
      started[run] = true
      if redis.call('EXISTS', rkey(run, 'jobs')) == 0 then
        -- The run's first jobs: its counters and failure stream start complete.
        redis.call('HSET', rkey(run, 'tally'), 'counted', '1', 'failures_kept', '1')
      end
    end
    local fd, fe, gt, x = share_of(state, f['frames_done'], f['frames_expected'],
      f['gt_suspect'], f['failure_class'], f['exclude_reason'])
    for _, v in ipairs({'created_at', NOW, 'attempts', 0, 'state', state, 'updated_at', NOW,
        'tally', cjson.encode({fd, fe, gt, x})}) do
      args[#args + 1] = v
    end
    if state == 'queued' then
      args[#args + 1] = 'queued_at'
      args[#args + 1] = NOW
    end
    redis.call('HSET', unpack(args))
    push(rkey(run, 'jobs'), 0, id)
    push(rkey(run, 'st:' .. state), NOW, id)
    local counts, t = rkey(run, 'counts'), rkey(run, 'tally')
    bump(counts, 'total', 1)
    bump(counts, state, 1)
    bump(counts, group .. '|' .. state, 1)
    bump(t, 'fd', fd)
    bump(t, group .. '|fd', fd)
    bump(t, 'fe', fe)
    bump(t, group .. '|fe', fe)
    bump(t, group .. '|gt', gt)
    if x ~= '' then bump_reason(run, x, 1) end
    event(run, id, 'planned', {'to', state, 'previous', f['previous'] or ''})
    added[#added + 1] = id
  end
end
for key, m in pairs(members) do
  for a = 1, #m, 1000 do
    redis.call('ZADD', key, unpack(m, a, math.min(a + 999, #m)))
  end
end
for key, h in pairs(sums) do
  for field, by in pairs(h) do
    if by ~= 0 then redis.call('HINCRBY', key, field, by) end
  end
end
return added
