-- Bring jobs of a run that predate its counters into them (a ledger written before the
-- counters existed; common.lua's recount). ARGV[3]: run, ARGV[4]: '1' when these are the last
-- of the run's jobs, then job ids. A job that already has its tally is left alone (a
-- transition since counted it), so passes may overlap and repeat. The last pass also
-- rebuilds the run's failure stream from the history and marks the run counted.
-- Returns how many jobs it counted.
local run, last = ARGV[3], ARGV[4] == '1'
local n = 0
for i = 5, #ARGV do
  local id = ARGV[i]
  local j = redis.call('HMGET', jkey(id), 'state', 'group', 'tally')
  if j[1] and not j[3] then
    local entered = nil
    if j[1] == 'succeeded' then
      entered = tonumber(redis.call('ZSCORE', rkey(run, 'st:succeeded'), id))
    end
    recount(id, run, j[2], j[1], nil, entered)
    n = n + 1
  end
end
if last then
  local t = rkey(run, 'tally')
  if redis.call('HGET', t, 'failures_kept') ~= '1' then
    -- The newest failed attempts of the history, oldest first, under their own ids.
    local found = {}
    local rows = redis.call('XREVRANGE', rkey(run, 'events'), '+', '-', 'COUNT', 20000)
    for _, row in ipairs(rows) do
      local f = row[2]
      for i = 1, #f, 2 do
        if f[i] == 'type' then
          local kind = f[i + 1]
          if kind == 'failed' or kind == 'retry' or kind == 'lost' then
            found[#found + 1] = row
          end
          break
        end
      end
      if #found >= tonumber(FAILURES_KEPT) then break end
    end
    local key = rkey(run, 'failures')
    redis.call('DEL', key)
    for i = #found, 1, -1 do
      redis.call('XADD', key, found[i][1], unpack(found[i][2]))
    end
    redis.call('HSET', t, 'failures_kept', '1')
  end
  redis.call('HSET', t, 'counted', '1')
end
return n
