-- Return jobs whose lease has expired to the queue. ARGV[3..6]: lost cap, batch limit,
-- outage gap (ms), hold (ms). Returns {requeued ids, failed ids, held until}; the
-- caller publishes the requeued ones.
--
-- Every reaper pass stamps the ledger. A stamp older than the outage gap means no
-- reaper reached the ledger for that long (Redis was down or unreachable, or no
-- worker ran), and then neither, most likely, did the owners' heartbeats: their
-- leases may have run out while they kept rendering. So nothing is reaped for one
-- hold (a lease) after such a gap; owners that reconnect renew in time and keep their
-- jobs, and only the leases of owners that are really gone expire after it.
local lost_cap, limit = tonumber(ARGV[3]), tonumber(ARGV[4])
local gap_ms, hold_ms = tonumber(ARGV[5] or '0'), tonumber(ARGV[6] or '0')
local SEEN = P .. ':reaper_seen_at'
local seen = tonumber(redis.call('GET', SEEN) or '0')
redis.call('SET', SEEN, NOW)
if gap_ms > 0 and seen > 0 and NOW - seen > gap_ms then
  redis.call('SET', REAP_HOLD, NOW + hold_ms)
end
if reap_held() then return {{}, {}, redis.call('GET', REAP_HOLD)} end
local ids = redis.call('ZRANGEBYSCORE', LEASES, '-inf', NOW, 'LIMIT', 0, limit)
local requeued, failed = {}, {}
for _, id in ipairs(ids) do
  local k = jkey(id)
  local j = redis.call('HMGET', k, 'state', 'run', 'group', 'lease_deadline', 'owner')
  if j[1] == 'running' and tonumber(j[4] or '0') <= NOW then
    local to = lose(id, j[2], j[3], 'lost_worker',
      'lease expired (owner ' .. (j[5] or '?') .. ' stopped renewing it)', lost_cap)
    if to == 'queued' then
      requeued[#requeued + 1] = id
    else
      failed[#failed + 1] = id
    end
  elseif j[1] ~= 'running' then
    redis.call('ZREM', LEASES, id)
  end
end
return {requeued, failed, ''}
